//! Env-steps/s of the full online training loop (rollout + updates) for TD3 and for HIRO,
//! and where the time goes: acting and env stepping vs gradient updates, both measured in the
//! same run by `train::online::run_steps`' timers.
//!
//! Setup per learner: inverted-pendulum is too cheap to matter, so the bench uses the env
//! HIRO was built for, `hiro-antmaze` (obs 29, act 8; one copy on one host thread), with each
//! algorithm's paper shapes: TD3 256-256, batch 256; HIRO both levels 300-300, batch 100, c = 10,
//! 10-candidate correction, one high update per 10 low updates. `WARM` random steps fill
//! the buffers, then `STEPS` timed steps with one update per env step.
//!
//! Printed: env steps/s of the loop, updates/s, and `[ratio]` lines: the env's share of the
//! loop (rollout time / total) and HIRO's loop rate against TD3's. A pure-env baseline
//! (random actions, no learner) runs first in the same process, so the ratio of each loop to
//! it is the slow-down learning costs. HIRO runs a second time with `nn::adam`'s portable
//! one-thread loop (`use_portable_adam`), for the speed-up of the vectorised, chunked host
//! Adam on the update time. Last, `subgoal train --seeds` of the TD3 and the HIRO setup
//! (`SUBGOAL_BENCH_ALGOS`, default `td3,hiro`) over E members (`SUBGOAL_BENCH_MEMBERS`,
//! default 2; each `WARM` + `STEPS` env steps) three ways: separate
//! runs one after another (`--jobs 1`, the baseline), separate runs side by side (`--jobs E`),
//! and the default, the members in lockstep as one batched model (`train::lockstep`; HIRO:
//! one per level): the
//! ratios are the wall time saved. On the CPU each member's updates already use both cores,
//! so little; on a GPU lockstep pays an update's launches once for all E members.
//! `SUBGOAL_BENCH_DEVICE=wgpu` trains the seeds on the GPU, `SUBGOAL_BENCH_STEPS` sets each
//! member's env steps, and `SUBGOAL_BENCH_ONLINE=seeds` runs only that part. Run with `cargo bench --bench online_train`.

use burn::tensor::Device;
use std::time::Instant;
use subgoal::agents::hiro::{Hiro, HiroConfig};
use subgoal::agents::td3::Td3Config;
use subgoal::env::vector::VecEnv;
use subgoal::train::online::{
    Episodes, HiroLearner, OnlineLearner, OnlineSection, OnlineTiming, Td3Learner, Tick, run_steps,
};

const ENV: &str = "hiro-antmaze";
const WARM: u64 = 2_000;
const STEPS: u64 = 3_000;

fn measure(name: &str, learner: &mut dyn OnlineLearner, batch: usize) -> (f64, OnlineTiming) {
    let online = OnlineSection {
        warmup: WARM,
        ..OnlineSection::default()
    };
    let mut venv = VecEnv::new(ENV, 1, 1, 0).unwrap();
    let mut timing = OnlineTiming::default();
    let mut episodes = Episodes::new(venv.len());
    let tick = |tick: Tick<'_>| {
        tick.latest.clear();
        Ok(true)
    };
    run_steps(
        learner,
        &mut venv,
        &mut episodes,
        &online,
        batch,
        0,
        WARM,
        &mut timing,
        None,
        tick,
        |_, _, _, _| Ok(()),
    )
    .unwrap();
    let mut timing = OnlineTiming::default();
    let t0 = Instant::now();
    run_steps(
        learner,
        &mut venv,
        &mut episodes,
        &online,
        batch,
        WARM,
        WARM + STEPS,
        &mut timing,
        None,
        tick,
        |_, _, _, _| Ok(()),
    )
    .unwrap();
    let secs = t0.elapsed().as_secs_f64();
    let rate = STEPS as f64 / secs;
    println!(
        "{name}: {rate:.1} env steps/s of the full loop ({} updates, {:.1} updates/s); rollout {:.2} s, updates {:.2} s",
        timing.updates,
        timing.updates as f64 / secs,
        timing.rollout.as_secs_f64(),
        timing.update.as_secs_f64()
    );
    let total = (timing.rollout + timing.update).as_secs_f64();
    println!(
        "[ratio] {name} env (rollout) share of the loop: {:.3} (updates {:.3})",
        timing.rollout.as_secs_f64() / total,
        timing.update.as_secs_f64() / total
    );
    (rate, timing)
}

fn main() {
    subgoal::nn::device::tune_host_allocator();
    if std::env::var("SUBGOAL_BENCH_ONLINE").as_deref() == Ok("seeds") {
        seeds_three_ways();
        return;
    }
    let device = Device::flex();
    // Baseline: the env alone under random actions, through the same loop with no updates.
    let mut venv = VecEnv::new(ENV, 1, 1, 0).unwrap();
    let t0 = Instant::now();
    let mut actions = vec![0.0f32; 8];
    for k in 0..STEPS as usize {
        for (j, a) in actions.iter_mut().enumerate() {
            *a = (((k * 8 + j) * 2_654_435_761) % 2001) as f32 / 1000.0 - 1.0;
        }
        venv.step(&actions).unwrap();
    }
    let env_rate = STEPS as f64 / t0.elapsed().as_secs_f64();
    println!("baseline: {env_rate:.0} env steps/s ({ENV}, random actions, no learner)");

    let mut td3 = Td3Learner::new(Td3Config::default(), 29, 8, 1_000_000, 0, &device).unwrap();
    let (td3_rate, _) = measure("td3", &mut td3, 256);
    let (goal_dims, goal_bounds) = hiro_goal_space();
    let hiro_cfg = HiroConfig {
        goal_dims,
        goal_bounds,
        ..HiroConfig::default()
    };
    let mut hiro = HiroLearner::new(Hiro::new(hiro_cfg.clone(), 29, 8, &device).unwrap());
    let (hiro_rate, hiro_timing) = measure("hiro", &mut hiro, 100);
    // The same HIRO run with the host Adam as it was (the portable loop on one thread).
    subgoal::nn::adam::use_portable_adam(true);
    let mut baseline = HiroLearner::new(Hiro::new(hiro_cfg, 29, 8, &device).unwrap());
    let (_, portable_timing) = measure("hiro, portable Adam", &mut baseline, 100);
    subgoal::nn::adam::use_portable_adam(false);
    println!(
        "[ratio] hiro update time, portable Adam loop / adam_update: {:.3}",
        portable_timing.update.as_secs_f64() / hiro_timing.update.as_secs_f64()
    );
    println!("[ratio] td3 loop vs env alone: {:.4}", td3_rate / env_rate);
    println!(
        "[ratio] hiro loop vs env alone: {:.4}",
        hiro_rate / env_rate
    );
    println!("[ratio] hiro loop vs td3 loop: {:.3}", hiro_rate / td3_rate);
    seeds_three_ways();
}

/// Wall time of an E-seed online `--seeds` run of TD3 and of HIRO (`SUBGOAL_BENCH_ALGOS`,
/// default `td3,hiro`): separate runs one after another, side by side (`--jobs E`), and in
/// lockstep as one batched model (the default; HIRO: one per level).
fn seeds_three_ways() {
    let algos = std::env::var("SUBGOAL_BENCH_ALGOS").unwrap_or_else(|_| "td3,hiro".into());
    for algo in algos.split(',').map(str::trim).filter(|a| !a.is_empty()) {
        seeds_three_ways_of(algo);
    }
}

fn seeds_three_ways_of(algo: &str) {
    let dir = std::env::temp_dir().join(format!(
        "subgoal-bench-online-seeds-{algo}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join(format!("{algo}.toml"));
    let device = std::env::var("SUBGOAL_BENCH_DEVICE").unwrap_or_else(|_| "cpu".into());
    let members: u64 = std::env::var("SUBGOAL_BENCH_MEMBERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    let seeds: Vec<u64> = (0..members).collect();
    // Env steps per member (`SUBGOAL_BENCH_STEPS`, for a short run on a slow adapter), the
    // first `WARM` of them (at most half) random.
    let steps: u64 = std::env::var("SUBGOAL_BENCH_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(WARM + STEPS);
    let warmup = WARM.min(steps / 2);
    // The shapes of `main`'s learners: TD3 batch 256; HIRO batch 100 over the 15 goal dims.
    let (section, batch) = match algo {
        "td3" => (String::new(), 256),
        "hiro" => {
            let (dims, bounds) = hiro_goal_space();
            (
                format!("[online.hiro]\ngoal_dims = {dims:?}\ngoal_bounds = {bounds:?}\n"),
                100,
            )
        }
        other => panic!("SUBGOAL_BENCH_ALGOS: `{other}` is not td3 or hiro"),
    };
    let text = format!(
        "[env]\nname = \"{ENV}\"\n[online]\nalgorithm = \"{algo}\"\nwarmup = {warmup}\n{section}\
         [train]\nsteps = {steps}\nbatch_size = {batch}\neval_every = 0\neval_episodes = 1\n\
         log_every = 1000\ndevice = \"{device}\"\n"
    );
    std::fs::write(&config, text).unwrap();
    let wall = |jobs: usize| {
        let t0 = Instant::now();
        subgoal::train::members::train_seeds(
            &subgoal::train::TrainOptions {
                config: Some(config.clone()),
                out: dir.join(format!("jobs-{jobs}")),
                online_members: subgoal::train::runner::OnlineMembers::from_jobs(Some(jobs)),
                quiet: true,
                ..Default::default()
            },
            &seeds,
        )
        .unwrap();
        t0.elapsed().as_secs_f64()
    };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let e = members as usize;
    let (one, side, lockstep) = (wall(1), wall(e), wall(0));
    let run = format!("{algo} --seeds 0..{members} on {device}");
    println!(
        "[ratio] {run}, one after another / side by side (--jobs {e}): {one:.1} s / {side:.1} s = {:.2}× ({cores} cores)",
        one / side,
    );
    println!(
        "[ratio] {run}, one after another / lockstep (one batched model): {one:.1} s / {lockstep:.1} s = {:.2}×",
        one / lockstep,
    );
    println!(
        "[ratio] {run}, side by side / lockstep: {side:.1} s / {lockstep:.1} s = {:.2}×",
        side / lockstep,
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// HIRO's goal space on hiro-antmaze: the first 15 obs dims (position, orientation, joint
/// angles) and their bounds, as the paper's.
fn hiro_goal_space() -> (Vec<usize>, Vec<f32>) {
    (
        (0..15).collect(),
        vec![
            10.0, 10.0, 0.5, 1.0, 1.0, 1.0, 1.0, 0.5, 0.3, 0.5, 0.3, 0.5, 0.3, 0.5, 0.3,
        ],
    )
}
