//! Batched multi-member training throughput (issue 6 §5): member-updates/s of E agents (every
//! offline agent with a batched form) trained as one batched model (`agents::batched`) for E = 1, 8, 32, against E
//! separate agents updated one after another, measured in the same run at CORL shapes
//! (256×256 MLPs, batch 256, obs 29, act 8).
//!
//! The two are timed in alternating rounds and the ratio is the median of the rounds' ratios,
//! so a machine that speeds up or slows down during the run does not favour either side.
//! Separate runs' member-updates/s is the single agent's updates/s: on one device E separate
//! runs share it, so E of them together do no more than one does alone (running them as
//! parallel processes only splits the same cores or GPU). The batched model's
//! member-updates/s is E / (seconds per batched update). Each member's batch is uploaded
//! every update in both cases; batch sampling is not timed.
//!
//! Bars: E = 8 gives ≥ 1.3× the separate runs' member-updates/s on the CPU and ≥ 4× on a GPU.
//! `SUBGOAL_BENCH_DEVICE=cpu|wgpu|auto` picks the device (default cpu) and
//! `SUBGOAL_BENCH_KINDS=iql,cql` the agents (default: every batched one) and
//! `SUBGOAL_BENCH_MEMBERS=8` the member counts (default 1,8,32); run with
//! `cargo bench --bench batched_update`.

#[allow(dead_code)] // not every bench uses every helper
mod common;

use rand::SeedableRng;
use rand::rngs::SmallRng;
use std::time::Instant;
use subgoal::agents::{AgentDims, Batch, batched, registry};
use subgoal::nn::device::{DeviceChoice, resolve_device};
use subgoal::nn::normalizer::InputNormalizer;

const B: usize = 256;
const OBS: usize = 29;
const ACT: usize = 8;
const GROUP: &str = "batched_update";
/// Seconds of timed updates per E (after warm-up), both sides together.
const BUDGET_S: f64 = 8.0;
/// Alternating rounds per E, at least.
const ROUNDS: usize = 5;

fn batch(rng: &mut SmallRng) -> Batch {
    common::uniform_batch(rng, B, OBS, ACT)
}

/// Median seconds per call of `f` over `calls` calls (each call reads its metrics back, so
/// device work is done).
fn median_secs(calls: usize, f: &mut dyn FnMut()) -> f64 {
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

/// Seconds per call of `separate` and of `batched`, measured in alternating rounds (so drift
/// in the machine's speed hits both alike), and the median over rounds of their ratio
/// `separate / batched`: (median separate s, median batched s, median ratio).
fn paired(separate: &mut dyn FnMut(), batched: &mut dyn FnMut()) -> (f64, f64, f64) {
    for _ in 0..2 {
        separate();
        batched();
    }
    // Calls per round: about a tenth of the budget per side, at least 3.
    let probe = Instant::now();
    batched();
    let calls = ((BUDGET_S / 20.0 / probe.elapsed().as_secs_f64().max(1e-6)) as usize).clamp(3, 50);
    let start = Instant::now();
    let (mut s, mut b, mut r) = (Vec::new(), Vec::new(), Vec::new());
    while r.len() < ROUNDS || (start.elapsed().as_secs_f64() < BUDGET_S && r.len() < 4 * ROUNDS) {
        let (ts, tb) = (median_secs(calls, separate), median_secs(calls, batched));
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

fn main() {
    let choice: DeviceChoice = std::env::var("SUBGOAL_BENCH_DEVICE")
        .unwrap_or_else(|_| "cpu".into())
        .parse()
        .expect("SUBGOAL_BENCH_DEVICE: cpu, wgpu or auto");
    let chosen = resolve_device(choice).expect("device");
    let device = chosen.device.clone();
    let gpu = chosen.backend != "cpu";
    println!(
        "[setup] {GROUP}: {} ({}); rayon threads: {}",
        chosen.adapter.as_deref().unwrap_or(chosen.backend),
        chosen.reason,
        rayon::current_num_threads()
    );
    let dims = AgentDims {
        obs_dim: OBS,
        act_dim: ACT,
        goal_dim: 0,
    };
    let norm = InputNormalizer::identity(OBS, 0);
    let mut rng = SmallRng::seed_from_u64(0);
    let batches: Vec<Batch> = (0..32).map(|_| batch(&mut rng)).collect();
    let members: Vec<usize> = std::env::var("SUBGOAL_BENCH_MEMBERS")
        .unwrap_or_else(|_| "1,8,32".into())
        .split(',')
        .map(|x| {
            x.trim()
                .parse()
                .expect("SUBGOAL_BENCH_MEMBERS: a list like 1,8,32")
        })
        .collect();
    let wanted = std::env::var("SUBGOAL_BENCH_KINDS").ok();
    let kinds = subgoal::agents::batched::KINDS.iter().filter(|k| {
        wanted
            .as_deref()
            .is_none_or(|w| w.split(',').any(|x| x.trim() == **k))
    });
    for kind in kinds {
        // Default (CORL) configs, seed s.
        let table = |seed: u64| {
            let mut t = toml::map::Map::new();
            t.insert("seed".into(), toml::Value::Integer(seed as i64));
            toml::Value::Table(t)
        };
        let mut single =
            registry::build(kind, table(0), dims, norm.clone(), &device).expect("agent");
        let mut separate = || {
            single
                .update(&batches[0])
                .expect("update")
                .read()
                .expect("read");
        };
        for &e in &members {
            let tables: Vec<_> = (0..e as u64).map(table).collect();
            let mut stacked =
                batched::build(kind, &tables, dims, norm.clone(), &device).expect("stack");
            let mut batched = || {
                for m in stacked.update(&batches[..e]).expect("update") {
                    m.read().expect("read");
                }
            };
            let (single_s, batched_s, per_round) = paired(&mut separate, &mut batched);
            // Member-updates/s: E per batched update against one per separate update.
            let ratio = e as f64 * per_round;
            let bar = match (e, gpu) {
                (8, false) => format!("; bar ≥ 1.3× (CPU): {}", pass(ratio >= 1.3)),
                (8, true) => format!("; bar ≥ 4× (GPU): {}", pass(ratio >= 4.0)),
                _ => String::new(),
            };
            println!(
                "[ratio] {GROUP}: {kind}: E = {e}: {:.2} ms per batched update = {:.1} \
                 member-updates/s; separate runs {:.2} ms per update = {:.1} member-updates/s; \
                 {ratio:.2}× separate runs (median over alternating rounds){bar}",
                batched_s * 1e3,
                e as f64 / batched_s,
                single_s * 1e3,
                1.0 / single_s,
            );
        }
    }
}

fn pass(ok: bool) -> &'static str {
    if ok { "PASS" } else { "FAIL" }
}
