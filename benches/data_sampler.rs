//! Data-layer hot paths on a synthetic antmaze-shaped dataset (1M rows, obs 29, act 8,
//! 1000-step episodes ending in timeouts).
//!
//! - Goal-relabeled batches of 256 (future/random/next goals mixed, geometric offsets,
//!   sparse reward in a 2-D goal space), against a plain memcpy-gather of 256 random
//!   observation rows measured in the same run. Bar: >= 1M sampled transitions/s on one core.
//! - Loading a 1M-transition D4RL file (all keys antmaze files have) against
//!   `std::fs::read` of the same file. Bar: load time <= 2× raw read.

mod common;

use criterion::Throughput;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::hint::black_box;
use std::path::PathBuf;
use subgoal::data::{
    Dataset, DatasetParts, FutureOffset, GoalBatch, GoalSampler, GoalSamplerConfig, GoalSpace,
    Infos, NoisyGoalConfig, RewardRule, Rows, TransitionBatch, UniformSampler, d4rl,
};

const N: usize = 1_000_000;
const OBS: usize = 29;
const ACT: usize = 8;
const BATCH: usize = 256;
const EPISODE: usize = 1000;

fn synthetic() -> Dataset {
    let mut rng = SmallRng::seed_from_u64(0);
    let mut uniform =
        |len: usize| -> Vec<f32> { (0..len).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let observations = Rows::new(uniform(N * OBS), OBS);
    let actions = Rows::new(uniform(N * ACT), ACT);
    let rewards: Vec<f32> = uniform(N)
        .into_iter()
        .map(|x| (x > 0.9) as u8 as f32)
        .collect();
    let infos = Infos {
        goal: Some(Rows::new(uniform(N * 2), 2)),
        qpos: Some(Rows::new(uniform(N * 15), 15)),
        qvel: Some(Rows::new(uniform(N * 14), 14)),
    };
    Dataset::new(DatasetParts {
        origin: PathBuf::from("<synthetic>"),
        observations,
        actions,
        rewards,
        terminals: vec![false; N],
        timeouts: (0..N).map(|i| i % EPISODE == EPISODE - 1).collect(),
        next_observations: None,
        infos,
        source: None,
    })
    .unwrap()
}

fn bench_sampler(c: &mut criterion::Criterion, ds: &Dataset) {
    let mut group = c.benchmark_group("data_sampler");
    group.throughput(Throughput::Elements(BATCH as u64));

    let obs = ds.observations().as_slice();
    let mut rng = SmallRng::seed_from_u64(1);
    let mut gathered = vec![0.0f32; BATCH * OBS];
    group.bench_function("gather_256_rows", |b| {
        b.iter(|| {
            for r in 0..BATCH {
                let i = rng.random_range(0..N);
                gathered[r * OBS..(r + 1) * OBS].copy_from_slice(&obs[i * OBS..(i + 1) * OBS]);
            }
            black_box(gathered[0])
        })
    });

    let mut uniform = UniformSampler::new(ds, 2).unwrap();
    let mut tb = TransitionBatch::for_dataset(ds, BATCH);
    group.bench_function("uniform_256", |b| {
        b.iter(|| {
            uniform.sample_into(&mut tb);
            black_box(tb.rewards[0])
        })
    });

    let space = GoalSpace::from_indices(OBS, &[0, 1]).unwrap();
    let cfg = GoalSamplerConfig {
        p_future: 0.7,
        p_random: 0.2,
        p_next: 0.1,
        future_offset: FutureOffset::Geometric { p: 0.01 },
        reward: RewardRule::Sparse { epsilon: 0.5 },
        noisy: NoisyGoalConfig {
            eta: 0.0,
            ..Default::default()
        },
        respect_dataset_terminals: true,
    };
    let mut goal = GoalSampler::new(ds, space.clone(), cfg, 3).unwrap();
    let mut gb = GoalBatch::for_sampler(&goal, BATCH);
    group.bench_function("goal_relabeled_256", |b| {
        b.iter(|| {
            goal.sample_into(&mut gb, None).unwrap();
            black_box(gb.rewards[0])
        })
    });

    let tdm = GoalSamplerConfig {
        reward: RewardRule::Tdm,
        future_offset: FutureOffset::Uniform { max_horizon: 50 },
        ..cfg
    };
    let mut goal_tdm = GoalSampler::new(ds, space, tdm, 4).unwrap();
    let mut gb_tdm = GoalBatch::for_sampler(&goal_tdm, BATCH);
    group.bench_function("goal_relabeled_tdm_256", |b| {
        b.iter(|| {
            goal_tdm.sample_into(&mut gb_tdm, None).unwrap();
            black_box(gb_tdm.rewards[0])
        })
    });
    group.finish();
}

fn bench_load(c: &mut criterion::Criterion, ds: &Dataset, path: &std::path::Path) {
    d4rl::save(path, ds, "bench: synthetic antmaze-shaped").unwrap();
    let mut group = c.benchmark_group("data_load");
    group.sample_size(10);
    group.bench_function("fs_read", |b| {
        b.iter(|| black_box(std::fs::read(path).unwrap().len()))
    });
    group.bench_function("d4rl_load", |b| {
        b.iter(|| black_box(d4rl::load(path).unwrap().len()))
    });
    group.finish();
}

fn main() {
    let ds = synthetic();
    let dir = std::env::temp_dir().join(format!("subgoal-bench-data-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("d4rl_1m.hdf5");

    let mut c = common::criterion();
    bench_sampler(&mut c, &ds);
    bench_load(&mut c, &ds, &path);
    c.final_summary();
    let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    let _ = std::fs::remove_dir_all(&dir);

    for id in [
        "goal_relabeled_256",
        "goal_relabeled_tdm_256",
        "uniform_256",
    ] {
        match common::median_ns("data_sampler", id) {
            Some(ns) => {
                let per_s = BATCH as f64 / (ns * 1e-9);
                let verdict = if per_s >= 1e6 { "PASS" } else { "FAIL" };
                println!(
                    "[ratio] data_sampler: {id} = {per_s:.3e} transitions/s ({ns:.0} ns / batch of {BATCH}); bar >= 1e6: {verdict}"
                );
            }
            None => println!("[ratio] data_sampler: {id} estimates missing (filtered out?)"),
        }
    }
    // No bar on this one: it says what goal relabeling costs over the cheapest possible gather.
    match (
        common::median_ns("data_sampler", "gather_256_rows"),
        common::median_ns("data_sampler", "goal_relabeled_256"),
    ) {
        (Some(g), Some(r)) => println!(
            "[ratio] data_sampler: goal-relabeled batch / memcpy-gather of 256 obs rows = {:.3} ({r:.0} ns / {g:.0} ns); no bar",
            r / g
        ),
        _ => println!("[ratio] data_sampler: gather estimates missing (filtered out?)"),
    }
    common::report_ratio(
        "data_load",
        "fs_read",
        "d4rl_load",
        &format!(
            "D4RL load time / std::fs::read time ({:.0} MB file)",
            size as f64 / 1e6
        ),
        |r| r <= 2.0,
        "<= 2.00",
    );
}
