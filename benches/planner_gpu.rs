//! One CEM plan on the wgpu backend against the CPU backend, in the same run, at seed 000's
//! network shapes (value 256×256 on state 29 + goal 2, decoder 64×64, latent 8; H 10, N 10)
//! and K = 512, 4096, 16384: ms per plan, candidate subgoals/s (K·H·N per plan), and the
//! wgpu/cpu speedup. Bar (issue 6, on an H100): a 4096 × 10 × 10 plan in ≤ 3 ms.
//!
//! A plan's time includes the upload, the submit and the mapped readback of the plan, so
//! the clock stops only after the queue has finished. On a software adapter (lavapipe) the
//! GPU figures are meaningless (it runs the kernels on the CPU) and are labelled so; with no
//! adapter at all the CPU runs alone. Each bench is 10 plans (criterion's flat sampling),
//! because one plan at K = 16384 takes seconds on two CPU cores. On a software adapter a
//! K = 512 plan takes about 15 s, so there the wgpu backend is timed by one plan at K = 512
//! and 4096 (outside criterion, the clock still stopped after the readback) and skips 16384.

mod common;

use criterion::SamplingMode;
use std::hint::black_box;
use std::time::Instant;
use subgoal::gpu::WgpuPlanner;
use subgoal::nn::device::DeviceChoice;
use subgoal::planner::cpu::CpuPlanner;
use subgoal::planner::mlp::{Activation, FlatMlp};
use subgoal::planner::{PlanRequest, PlannerBackend, PlannerConfig, PlannerModel};

const STATE: usize = 29;
const GOAL: usize = 2;
const LATENT: usize = 8;
const KS: [usize; 3] = [512, 4096, 16384];

fn model() -> PlannerModel {
    let decoder = FlatMlp::random(
        &[GOAL + LATENT, 64, 64, GOAL],
        Activation::Relu,
        Activation::Identity,
        1,
    );
    let value = FlatMlp::random(
        &[STATE + GOAL, 256, 256, 1],
        Activation::Relu,
        Activation::Identity,
        2,
    );
    PlannerModel::new(decoder, value, STATE, GOAL, LATENT, vec![0, 1]).unwrap()
}

fn config(k: usize) -> PlannerConfig {
    PlannerConfig {
        samples: k,
        horizon: 10,
        iterations: 10,
        ..Default::default()
    }
}

fn bench_backend(
    group: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    id: String,
    backend: &mut dyn PlannerBackend,
    m: &PlannerModel,
    config: &PlannerConfig,
    state: &[f32],
) {
    group.bench_function(id, |b| {
        let mut seed = 0;
        b.iter(|| {
            seed += 1;
            let req = PlanRequest {
                state,
                start_goal: &state[..GOAL],
                goal: &[5.0, 5.0],
                horizon: config.horizon,
                seed,
                warm_mean: None,
            };
            black_box(backend.plan(m, config, &req).unwrap().objective)
        })
    });
}

fn main() {
    let m = model();
    let state = vec![0.1f32; STATE];
    let (mut gpu, adapter, software) = match subgoal::gpu::select(DeviceChoice::Wgpu) {
        Ok(sel) => {
            let ctx = sel.context.expect("wgpu gives a device or an error");
            println!("[device] {}", sel.reason);
            let (adapter, software) = (ctx.adapter.clone(), ctx.software);
            (
                Some(WgpuPlanner::new(ctx, &m).expect("wgpu planner pipelines")),
                adapter,
                software,
            )
        }
        Err(e) => {
            println!("[device] no wgpu adapter ({e}); CPU figures only");
            (None, String::new(), false)
        }
    };
    // Both backends must plan the same thing before their times mean anything.
    if let Some(gpu) = gpu.as_mut() {
        let c = config(512);
        let req = PlanRequest {
            state: &state,
            start_goal: &state[..GOAL],
            goal: &[5.0, 5.0],
            horizon: 10,
            seed: 7,
            warm_mean: None,
        };
        let a = CpuPlanner::new().plan(&m, &c, &req).unwrap();
        let b = gpu.plan(&m, &c, &req).unwrap();
        println!(
            "[check] K=512 plan objective: cpu {:.5}, wgpu {:.5}",
            a.objective, b.objective
        );
    }
    let mut c = common::criterion();
    let mut group = c.benchmark_group("planner_gpu");
    group.sampling_mode(SamplingMode::Flat).sample_size(10);
    let mut one_plan: Vec<(usize, f64)> = Vec::new();
    for k in KS {
        let config = config(k);
        let mut cpu = CpuPlanner::new();
        bench_backend(
            &mut group,
            format!("cpu_k{k}"),
            &mut cpu,
            &m,
            &config,
            &state,
        );
        match gpu.as_mut() {
            Some(gpu) if software => {
                if k <= 4096 {
                    let req = PlanRequest {
                        state: &state,
                        start_goal: &state[..GOAL],
                        goal: &[5.0, 5.0],
                        horizon: config.horizon,
                        seed: 1,
                        warm_mean: None,
                    };
                    let t = Instant::now();
                    black_box(gpu.plan(&m, &config, &req).unwrap());
                    one_plan.push((k, t.elapsed().as_nanos() as f64));
                }
            }
            Some(gpu) => bench_backend(&mut group, format!("wgpu_k{k}"), gpu, &m, &config, &state),
            None => {}
        }
    }
    group.finish();
    c.final_summary();
    let per_plan = |k: usize| (k * 10 * 10) as f64;
    for k in KS {
        let Some(cpu) = common::median_ns("planner_gpu", &format!("cpu_k{k}")) else {
            println!("[ratio] planner_gpu K={k}: estimates missing (filtered out?)");
            continue;
        };
        let cpu_line = format!(
            "cpu {:.2} ms/plan, {:.3e} candidate subgoals/s",
            cpu / 1e6,
            per_plan(k) / (cpu / 1e9)
        );
        let gpu_ns = if software {
            one_plan.iter().find(|(kk, _)| *kk == k).map(|(_, ns)| *ns)
        } else {
            common::median_ns("planner_gpu", &format!("wgpu_k{k}"))
        };
        match gpu_ns {
            Some(g) => {
                let bar = if k != 4096 {
                    String::new()
                } else if software {
                    "; bar <= 3 ms on an H100: not measurable on a software adapter".to_string()
                } else {
                    format!(
                        "; bar <= 3 ms on an H100: {}",
                        if g <= 3e6 { "PASS" } else { "FAIL" }
                    )
                };
                println!(
                    "[ratio] planner_gpu K={k}: wgpu {:.2} ms/plan, {:.3e} candidate subgoals/s on {adapter}{}; {cpu_line}; wgpu speedup over cpu = {:.2}x{bar}",
                    g / 1e6,
                    per_plan(k) / (g / 1e9),
                    if software {
                        " (software adapter, one plan: meaningless)"
                    } else {
                        ""
                    },
                    cpu / g,
                );
            }
            None if software => println!(
                "[ratio] planner_gpu K={k}: wgpu skipped on the software adapter {adapter} (one plan would take minutes); {cpu_line}"
            ),
            None => println!("[ratio] planner_gpu K={k}: no wgpu adapter; {cpu_line}"),
        }
    }
}
