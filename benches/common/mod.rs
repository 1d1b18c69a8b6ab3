#![allow(dead_code)] // each bench uses a subset
//! Shared bench plumbing: criterion with a known output folder, and ratios against a
//! baseline measured in the same run (read back from criterion's estimates).

use criterion::Criterion;
use std::path::PathBuf;

pub fn criterion_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("target"));
    target.join("criterion")
}

pub fn criterion() -> Criterion {
    Criterion::default()
        .output_directory(&criterion_dir())
        .warm_up_time(std::time::Duration::from_millis(500))
        .measurement_time(std::time::Duration::from_secs(3))
        .sample_size(20)
        .configure_from_args()
}

/// Median time per iteration (ns) of `group/id` from this run's estimates.
pub fn median_ns(group: &str, id: &str) -> Option<f64> {
    let path = criterion_dir()
        .join(group)
        .join(id)
        .join("new")
        .join("estimates.json");
    let text = std::fs::read_to_string(path).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["median"]["point_estimate"].as_f64()
}

/// Prints `candidate / baseline` time and a pass/fail against `bar` (a bound on the ratio).
pub fn report_ratio(
    group: &str,
    baseline: &str,
    candidate: &str,
    what: &str,
    bar_ok: impl Fn(f64) -> bool,
    bar: &str,
) {
    match (median_ns(group, baseline), median_ns(group, candidate)) {
        (Some(b), Some(c)) => {
            let r = c / b;
            let verdict = if bar_ok(r) { "PASS" } else { "FAIL" };
            println!(
                "[ratio] {group}: {what} = {r:.3} ({candidate} {c:.0} ns / {baseline} {b:.0} ns); bar {bar}: {verdict}"
            );
        }
        _ => println!("[ratio] {group}: estimates missing (filtered out?)"),
    }
}

/// A batch of `b` uniform(−1, 1) transitions (masks 1) for an agent of `obs` × `act`: the
/// agent benches' fixed input.
pub fn uniform_batch(
    rng: &mut rand::rngs::SmallRng,
    b: usize,
    obs: usize,
    act: usize,
) -> subgoal::agents::Batch {
    use rand::Rng;
    let mut u = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    subgoal::agents::Batch {
        obs: u(b * obs),
        actions: u(b * act),
        rewards: u(b),
        next_obs: u(b * obs),
        masks: vec![1.0; b],
        goals: None,
        batch_size: b,
        obs_dim: obs,
        act_dim: act,
        goal_dim: 0,
        returns: None,
    }
}
