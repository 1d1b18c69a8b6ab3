//! One CEM planning call on the CPU backend at seed 000's settings (K 500, H 10, N 10, value
//! 256×256 on state 29 + goal 2, decoder 64×64, latent 8) and at K 4096: ms per plan,
//! candidate subgoals/s, and achieved GFLOP/s next to the peak GEMM GFLOP/s this bench
//! measures at the value net's hidden shape. Bar (issue 5): planning ≥ 60% of that peak.
//!
//! GFLOP/s counts the matrix products the backend performs: the value net's first layer
//! costs 2·goal_dim multiply-adds per hidden unit there, not (state + goal)
//! (`PlannerModel::value_macs_per_term`), so skipped work never counts as achieved work.

mod common;

use std::hint::black_box;
use subgoal::planner::cpu::CpuPlanner;
use subgoal::planner::mlp::{Activation, FlatMlp};
use subgoal::planner::{PlanRequest, PlannerBackend, PlannerConfig, PlannerModel};

const STATE: usize = 29;
const GOAL: usize = 2;
const LATENT: usize = 8;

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

fn plan_flops(m: &PlannerModel, c: &PlannerConfig) -> f64 {
    let (k, h) = (c.samples as f64, c.horizon as f64);
    let per_iter =
        h * k * m.decoder.macs_per_row() as f64 + k * (h + 1.0) * m.value_macs_per_term() as f64;
    2.0 * per_iter * c.iterations as f64
}

fn main() {
    let mut c = common::criterion();
    let m = model();
    let state = vec![0.1f32; STATE];
    let mut group = c.benchmark_group("planner_cpu");
    let mut flops = Vec::new();
    for k in [500usize, 4096] {
        let config = PlannerConfig {
            samples: k,
            ..Default::default()
        };
        flops.push((k, plan_flops(&m, &config), config.clone()));
        let mut cpu = CpuPlanner::new();
        group.bench_function(format!("plan_k{k}"), |b| {
            let mut seed = 0;
            b.iter(|| {
                seed += 1;
                let req = PlanRequest {
                    state: &state,
                    start_goal: &state[..2],
                    goal: &[5.0, 5.0],
                    horizon: 10,
                    seed,
                    warm_mean: None,
                };
                black_box(cpu.plan(&m, &config, &req).unwrap().objective)
            })
        });
    }
    // Peak: the value net's 256×256 hidden layer as one GEMM over all K·(H+1) rows of K 4096.
    let rows = 4096 * 11;
    let a = vec![0.5f32; rows * 256];
    let w = vec![0.01f32; 256 * 256];
    let mut y = vec![0.0f32; rows * 256];
    group.bench_function("peak_gemm_45056x256x256", |b| {
        b.iter(|| unsafe {
            gemm::gemm(
                rows,
                256,
                256,
                y.as_mut_ptr(),
                1,
                256,
                false,
                a.as_ptr(),
                1,
                256,
                w.as_ptr(),
                1,
                256,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::Rayon(0),
            );
            black_box(y[0])
        })
    });
    group.finish();
    c.final_summary();
    let peak = common::median_ns("planner_cpu", "peak_gemm_45056x256x256")
        .map(|ns| 2.0 * (rows * 256 * 256) as f64 / ns);
    for (k, f, config) in flops {
        if let (Some(ns), Some(peak)) = (
            common::median_ns("planner_cpu", &format!("plan_k{k}")),
            peak,
        ) {
            let gflops = f / ns;
            let verdict = if gflops >= 0.6 * peak { "PASS" } else { "FAIL" };
            println!(
                "[ratio] planner_cpu K={k}: {:.2} ms/plan, {:.3e} candidate subgoals/s, {gflops:.1} GFLOP/s = {:.2} of peak GEMM {peak:.1} GFLOP/s; bar >= 0.60: {verdict}",
                ns / 1e6,
                (config.samples * config.horizon * config.iterations) as f64 / (ns / 1e9),
                gflops / peak
            );
        }
    }
}
