//! Batched multi-member training throughput (issue 6 §5): member-updates/s of E agents (IQL,
//! TD3+BC) trained as one batched model (`agents::batched`) for E = 1, 8, 32, against E
//! separate agents updated one after another, measured in the same run at CORL shapes
//! (256×256 MLPs, batch 256, obs 29, act 8).
//!
//! Separate runs' member-updates/s is the single agent's updates/s: on one device E separate
//! runs share it, so E of them together do no more than one does alone (running them as
//! parallel processes only splits the same cores or GPU). The batched model's
//! member-updates/s is E / (seconds per batched update). Each member's batch is uploaded
//! every update in both cases; batch sampling is not timed.
//!
//! Bars: E = 8 gives ≥ 1.3× the separate runs' member-updates/s on the CPU and ≥ 4× on a GPU.
//! `SUBGOAL_BENCH_DEVICE=cpu|wgpu|auto` picks the device (default cpu); run with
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
/// Seconds of timed updates per measurement (after warm-up).
const BUDGET_S: f64 = 4.0;

fn batch(rng: &mut SmallRng) -> Batch {
    common::uniform_batch(rng, B, OBS, ACT)
}

/// Median seconds per call of `f` (each call reads its metrics back, so device work is done).
fn median_secs(mut f: impl FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    let start = Instant::now();
    let mut t = Vec::new();
    while t.len() < 5 || (start.elapsed().as_secs_f64() < BUDGET_S && t.len() < 200) {
        let s = Instant::now();
        f();
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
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
    for kind in subgoal::agents::batched::KINDS {
        // Default (CORL) configs, seed s.
        let table = |seed: u64| {
            let mut t = toml::map::Map::new();
            t.insert("seed".into(), toml::Value::Integer(seed as i64));
            toml::Value::Table(t)
        };
        let mut single =
            registry::build(kind, table(0), dims, norm.clone(), &device).expect("agent");
        let separate = median_secs(|| {
            single
                .update(&batches[0])
                .expect("update")
                .read()
                .expect("read");
        });
        let separate_rate = 1.0 / separate;
        println!(
            "[bench] {GROUP}: {kind}: separate runs: {:.2} ms per update = {separate_rate:.1} \
             member-updates/s",
            separate * 1e3
        );
        for e in [1usize, 8, 32] {
            let tables: Vec<_> = (0..e as u64).map(table).collect();
            let mut stacked =
                batched::build(kind, &tables, dims, norm.clone(), &device).expect("stack");
            let secs = median_secs(|| {
                for m in stacked.update(&batches[..e]).expect("update") {
                    m.read().expect("read");
                }
            });
            let rate = e as f64 / secs;
            let ratio = rate / separate_rate;
            let bar = match (e, gpu) {
                (8, false) => format!("; bar ≥ 1.3× (CPU): {}", pass(ratio >= 1.3)),
                (8, true) => format!("; bar ≥ 4× (GPU): {}", pass(ratio >= 4.0)),
                _ => String::new(),
            };
            println!(
                "[ratio] {GROUP}: {kind}: E = {e}: {:.2} ms per batched update = {rate:.1} \
                 member-updates/s = {ratio:.2}× separate runs{bar}",
                secs * 1e3
            );
        }
    }
}

fn pass(ok: bool) -> &'static str {
    if ok { "PASS" } else { "FAIL" }
}
