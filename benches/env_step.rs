//! Env stepping throughput: the env layer vs raw `mj_step × frame_skip` on the same physics
//! states, and the vectorised runner on 1 vs 2 threads.
//! Bars (issue 2): env layer ≤ 10% over raw; 2 threads ≥ 1.7× one thread.

mod common;

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::hint::black_box;
use subgoal::env::sim::Sim;
use subgoal::env::vector::VecEnv;
use subgoal::env::{assets, make};

const STEPS: usize = 1000;

/// An action sequence, and the env's reset points and reset states along it, so the raw
/// baseline can traverse exactly the same physics states.
struct Script {
    actions: Vec<f32>,
    resets: Vec<(usize, Vec<f64>, Vec<f64>)>,
    start: (Vec<f64>, Vec<f64>),
}

fn script(name: &str) -> Script {
    let mut env = make(name).unwrap();
    let act = env.spec().act_dim;
    let mut rng = SmallRng::seed_from_u64(0);
    let actions: Vec<f32> = (0..STEPS * act)
        .map(|_| rng.random_range(-1.0..=1.0))
        .collect();
    env.reset(0);
    let start = (env.qpos().to_vec(), env.qvel().to_vec());
    let mut resets = Vec::new();
    let mut obs = vec![0.0; env.spec().obs_dim];
    for t in 0..STEPS {
        let o = env
            .step_into(&actions[t * act..(t + 1) * act], &mut obs)
            .unwrap();
        if o.terminated || o.truncated {
            env.reset_into(t as u64 + 1, &mut obs);
            resets.push((t, env.qpos().to_vec(), env.qvel().to_vec()));
        }
    }
    Script {
        actions,
        resets,
        start,
    }
}

fn bench_single(c: &mut criterion::Criterion, name: &str, model_file: &str, frame_skip: usize) {
    let s = script(name);
    let group_name = format!("env_step_{name}");
    let mut group = c.benchmark_group(&group_name);
    group.throughput(criterion::Throughput::Elements(STEPS as u64));

    let xml = assets::read_model(model_file).unwrap();
    let mut sim = Sim::from_xml_string("bench", model_file, &xml, frame_skip).unwrap();
    let nu = sim.nu();
    let mut ctrl = vec![0.0f64; nu];
    group.bench_function("raw_mj_step", |b| {
        b.iter(|| {
            sim.reset_to(&s.start.0, &s.start.1).unwrap();
            let mut next = 0;
            for t in 0..STEPS {
                for (c, a) in ctrl.iter_mut().zip(&s.actions[t * nu..(t + 1) * nu]) {
                    *c = *a as f64;
                }
                sim.set_ctrl(&ctrl);
                for _ in 0..frame_skip {
                    sim.raw_mj_step();
                }
                if next < s.resets.len() && s.resets[next].0 == t {
                    sim.reset_to(&s.resets[next].1, &s.resets[next].2).unwrap();
                    next += 1;
                }
            }
            black_box(sim.qpos()[0])
        })
    });

    let mut env = make(name).unwrap();
    let mut obs = vec![0.0f32; env.spec().obs_dim];
    group.bench_function("env_step", |b| {
        b.iter(|| {
            env.reset(0);
            let mut acc = 0.0f32;
            for t in 0..STEPS {
                let o = env
                    .step_into(&s.actions[t * nu..(t + 1) * nu], &mut obs)
                    .unwrap();
                acc += o.reward;
                if o.terminated || o.truncated {
                    env.reset_into(t as u64 + 1, &mut obs);
                }
            }
            black_box(acc)
        })
    });
    group.finish();
}

fn bench_vector(c: &mut criterion::Criterion) {
    const COPIES: usize = 8;
    const ROUNDS: usize = 100;
    let mut rng = SmallRng::seed_from_u64(1);
    let actions: Vec<f32> = (0..ROUNDS * COPIES * 3)
        .map(|_| rng.random_range(-1.0..=1.0))
        .collect();
    let mut group = c.benchmark_group("vec_env_hopper");
    group.throughput(criterion::Throughput::Elements((ROUNDS * COPIES) as u64));
    for threads in [1, 2] {
        let mut venv = VecEnv::new("hopper", COPIES, threads, 0).unwrap();
        group.bench_function(format!("threads_{threads}"), |b| {
            b.iter(|| {
                for r in 0..ROUNDS {
                    venv.step(&actions[r * COPIES * 3..(r + 1) * COPIES * 3])
                        .unwrap();
                }
                black_box(venv.obs[0])
            })
        });
    }
    group.finish();
}

fn main() {
    let mut c = common::criterion();
    bench_single(&mut c, "hopper", "hopper.xml", 4);
    bench_single(&mut c, "halfcheetah", "half_cheetah.xml", 5);
    bench_vector(&mut c);
    c.final_summary();
    for name in ["hopper", "halfcheetah"] {
        common::report_ratio(
            &format!("env_step_{name}"),
            "raw_mj_step",
            "env_step",
            "env layer time / raw mj_step time",
            |r| r <= 1.10,
            "<= 1.10",
        );
    }
    if let (Some(t1), Some(t2)) = (
        common::median_ns("vec_env_hopper", "threads_1"),
        common::median_ns("vec_env_hopper", "threads_2"),
    ) {
        let speedup = t1 / t2;
        let verdict = if speedup >= 1.7 { "PASS" } else { "FAIL" };
        println!(
            "[ratio] vec_env_hopper: 2-thread speedup = {speedup:.3} (1 thread {t1:.0} ns, 2 threads {t2:.0} ns); bar >= 1.70: {verdict}"
        );
    }
}
