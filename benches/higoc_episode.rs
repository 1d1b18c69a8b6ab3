//! Wall time of one 700-step episode with replanning (issue 5 §7; seed 000 reports 180 s for
//! HiGOC-IQL and 15 s for distance-HiGOC; bar ≤ 1.5 s on CPU), at seed 000's settings:
//! antmaze-umaze (state 29, 700 steps), an IQL low level with 256×256 networks, a decoder
//! with one hidden layer of 64, latent 8, K 500, H 10, N 10, patience 50, replan radius 0.5.
//!
//! The networks are untrained (random weights), so the subgoals mean nothing and the ant
//! flails: replanning is driven by patience (one plan per 50 steps), the rule's worst case
//! when subgoals are never reached. Baselines measured in the same run: the flat episode
//! (the low level and the physics without planning) and one planning call; their ratios say
//! where the time goes.

mod common;

use std::hint::black_box;
use subgoal::agents::iql::{Iql, IqlConfig};
use subgoal::agents::{Agent, AgentDims};
use subgoal::data::GoalSpace;
use subgoal::higoc::control::{ControlConfig, Method, Planning, run_episode};
use subgoal::nn::mlp::MlpConfig;
use subgoal::nn::normalizer::InputNormalizer;
use subgoal::planner::cpu::CpuPlanner;
use subgoal::planner::mlp::{Activation, FlatMlp};
use subgoal::planner::{PlanRequest, PlannerBackend, PlannerModel};

const ENV: &str = "antmaze-umaze";

fn main() {
    let mut c = common::criterion().sample_size(10);
    let mut env = subgoal::env::make(ENV).expect("antmaze-umaze (run tools/setup)");
    let spec = env.spec().clone();
    let space = GoalSpace::for_env(&spec).unwrap();
    let dims = AgentDims {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        goal_dim: space.dim(),
    };
    let agent = Iql::new(
        IqlConfig {
            actor: MlpConfig::new(&[256, 256]),
            critic: MlpConfig::new(&[256, 256]),
            value: MlpConfig::new(&[256, 256]),
            ..IqlConfig::default()
        },
        dims,
        InputNormalizer::identity(dims.obs_dim, dims.goal_dim),
        &burn::tensor::Device::flex(),
    )
    .unwrap();
    let latent = 8;
    let decoder = FlatMlp::random(
        &[dims.goal_dim + latent, 64, dims.goal_dim],
        Activation::Relu,
        Activation::Identity,
        1,
    );
    let model = PlannerModel::new(
        decoder,
        agent.export_value().unwrap(),
        dims.obs_dim,
        dims.goal_dim,
        latent,
        spec.goal.as_ref().unwrap().obs_indices.clone(),
    )
    .unwrap();
    let control = ControlConfig {
        final_approach_radius: 0.0,
        ..ControlConfig::default()
    };
    let mut backend = CpuPlanner::new();
    let mut plans = Vec::new();
    let mut group = c.benchmark_group("higoc_episode");
    for method in [Method::Flat, Method::Higoc, Method::DistanceHigoc] {
        let mut episode = 0;
        group.bench_function(method.name(), |b| {
            b.iter(|| {
                episode += 1;
                let planning = control.planner_for(method).map(|config| Planning {
                    model: &model,
                    backend: &mut backend,
                    config,
                });
                let t = run_episode(
                    env.as_mut(),
                    &agent,
                    &space,
                    method,
                    planning,
                    &control,
                    0,
                    episode,
                )
                .unwrap();
                assert_eq!(t.length, 700, "antmaze-umaze episodes run 700 steps");
                plans.push((method, t.plans.len()));
                black_box(t.wall_s)
            })
        });
    }
    let mut obs = vec![0.0f32; spec.obs_dim];
    env.reset_into(1, &mut obs);
    let config = control.planner_for(Method::Higoc).unwrap();
    group.bench_function("one_plan", |b| {
        let mut seed = 0;
        b.iter(|| {
            seed += 1;
            let req = PlanRequest {
                state: &obs,
                start_goal: &obs[..2],
                goal: &[0.0, 8.0],
                horizon: 10,
                seed,
                warm_mean: None,
            };
            black_box(backend.plan(&model, &config, &req).unwrap().objective)
        })
    });
    group.finish();
    c.final_summary();
    let plan_ns = common::median_ns("higoc_episode", "one_plan");
    for method in [Method::Flat, Method::Higoc, Method::DistanceHigoc] {
        let counts: Vec<usize> = plans
            .iter()
            .filter(|(m, _)| *m == method)
            .map(|&(_, n)| n)
            .collect();
        let mean_plans = counts.iter().sum::<usize>() as f64 / counts.len().max(1) as f64;
        if let (Some(ns), Some(flat), Some(plan)) = (
            common::median_ns("higoc_episode", method.name()),
            common::median_ns("higoc_episode", "flat"),
            plan_ns,
        ) {
            let s = ns / 1e9;
            let verdict = if s <= 1.5 { "PASS" } else { "FAIL" };
            println!(
                "[ratio] higoc_episode {}: {s:.3} s per 700-step episode, {mean_plans:.1} plans; = {:.2}× the flat episode, {:.1}× one plan ({:.1} ms); bar <= 1.5 s: {verdict}",
                method.name(),
                ns / flat,
                ns / plan,
                plan / 1e6
            );
        }
    }
}
