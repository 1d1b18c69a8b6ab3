#![allow(dead_code)] // each bench uses a subset
//! Shared bench plumbing: criterion with a known output folder, and ratios against a
//! baseline measured in the same run (read back from criterion's estimates).

use criterion::Criterion;
use std::path::PathBuf;
use std::time::Instant;

/// Alternating rounds of [`paired`], at least.
const ROUNDS: usize = 5;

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
        next_goals: None,
        batch_size: b,
        obs_dim: obs,
        act_dim: act,
        goal_dim: 0,
        returns: None,
    }
}

/// Median seconds per call of `f` over `calls` calls (`f` must wait for its device work, e.g.
/// by reading a result back).
pub fn median_secs(calls: usize, f: &mut dyn FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..calls)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

/// Seconds per call of `baseline` and of `candidate` over about `budget_s` seconds, measured in
/// alternating rounds (so drift in the machine's speed hits both alike), and the median over
/// rounds of their ratio `baseline / candidate`: (median baseline s, median candidate s,
/// median ratio).
pub fn paired(
    budget_s: f64,
    baseline: &mut dyn FnMut(),
    candidate: &mut dyn FnMut(),
) -> (f64, f64, f64) {
    for _ in 0..2 {
        baseline();
        candidate();
    }
    // Calls per round, per side: about a twentieth of the budget each, at least 3. Sized per
    // side, since the two can differ 30× (E = 32 members against one): with the slow side's
    // count a fast baseline got 3 calls a round, the first of them on caches the candidate
    // had just flushed, and its per-round medians (so the median ratio) swung by half.
    let calls_for = |f: &mut dyn FnMut()| {
        let probe = Instant::now();
        f();
        ((budget_s / 20.0 / probe.elapsed().as_secs_f64().max(1e-6)) as usize).clamp(3, 50)
    };
    let (calls_baseline, calls_candidate) = (calls_for(baseline), calls_for(candidate));
    let start = Instant::now();
    let (mut s, mut b, mut r) = (Vec::new(), Vec::new(), Vec::new());
    while r.len() < ROUNDS || (start.elapsed().as_secs_f64() < budget_s && r.len() < 4 * ROUNDS) {
        let (ts, tb) = (
            median_secs(calls_baseline, baseline),
            median_secs(calls_candidate, candidate),
        );
        s.push(ts);
        b.push(tb);
        r.push(ts / tb);
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (median(s), median(b), median(r))
}

pub fn pass(ok: bool) -> &'static str {
    if ok { "PASS" } else { "FAIL" }
}

/// The host CPU as `/proc/cpuinfo` names it, with its family/model (which tell apart CPUs that
/// share a marketing name, e.g. a Zen 1 and a Zen 4 "AMD EPYC") and its widest SIMD: CPU
/// figures from two machines of one class can differ by 2× on these alone.
pub fn cpu_line() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
            .unwrap_or_else(|| "?".into())
    };
    #[cfg(target_arch = "x86_64")]
    let simd = if std::arch::is_x86_feature_detected!("avx512f") {
        "AVX-512"
    } else if std::arch::is_x86_feature_detected!("avx2") {
        "AVX2"
    } else {
        "SSE"
    };
    #[cfg(not(target_arch = "x86_64"))]
    let simd = std::env::consts::ARCH;
    format!(
        "{} (family {}, model {}), {simd}",
        field("model name"),
        field("cpu family"),
        field("model")
    )
}

/// The device `SUBGOAL_BENCH_DEVICE=cpu|wgpu|auto` names (default cpu), announced as
/// `[setup] GROUP: adapter (why; rayon threads; host CPU)`.
pub fn bench_device(group: &str) -> subgoal::nn::device::ChosenDevice {
    let choice: subgoal::nn::device::DeviceChoice = std::env::var("SUBGOAL_BENCH_DEVICE")
        .unwrap_or_else(|_| "cpu".into())
        .parse()
        .expect("SUBGOAL_BENCH_DEVICE: cpu, wgpu or auto");
    let chosen = subgoal::nn::device::resolve_device(choice).expect("device");
    println!(
        "[setup] {group}: {} ({}); rayon threads: {}; host CPU: {}",
        chosen.adapter.as_deref().unwrap_or(chosen.backend),
        chosen.reason,
        rayon::current_num_threads(),
        cpu_line()
    );
    chosen
}
