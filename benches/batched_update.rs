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
//! First, on the CPU, the hidden layer's product alone (E × [256, 256] · [256, 256], one
//! batched product against E separate ones): the gain batching can give the GEMM share of an
//! update, which bounds the whole update's gain where the rest of it scales with the data.
//!
//! At E = 8 also: members of 8 settings (the per-member hyperparameters a `batch_settings`
//! sweep batches) against the 8 seeds of one setting, both batched.
//!
//! Bars: E = 8 gives ≥ 1.3× the separate runs' member-updates/s on the CPU and ≥ 4× on a GPU.
//! `SUBGOAL_BENCH_DEVICE=cpu|wgpu|auto` picks the device (default cpu) and
//! `SUBGOAL_BENCH_KINDS=iql,cql` the agents (default: every batched one) and
//! `SUBGOAL_BENCH_MEMBERS=8` the member counts (default 1,8,32); run with
//! `cargo bench --bench batched_update`.

mod common;

use rand::SeedableRng;
use rand::rngs::SmallRng;
use subgoal::agents::{AgentDims, Batch, batched, registry};
use subgoal::nn::normalizer::InputNormalizer;

const B: usize = 256;
const OBS: usize = 29;
const ACT: usize = 8;
const GROUP: &str = "batched_update";
/// Seconds of timed updates per E (after warm-up), both sides together.
const BUDGET_S: f64 = 8.0;

fn batch(rng: &mut SmallRng) -> Batch {
    common::uniform_batch(rng, B, OBS, ACT)
}

/// The hidden layer's product alone, E members' `[256, 256] × [256, 256]` as one batched
/// product against E separate ones: what batching gains on the GEMM share of an update (the
/// rest of an update scales with the data, not with the number of ops, on the CPU).
fn layer_products(device: &burn::tensor::Device, members: &[usize]) {
    use burn::tensor::{Distribution, Tensor};
    for &e in members {
        let lhs: Tensor<3> = Tensor::random([e, B, 256], Distribution::Default, device);
        let rhs: Tensor<3> = Tensor::random([e, 256, 256], Distribution::Default, device);
        let split = |t: &Tensor<3>, rows: usize| -> Vec<Tensor<2>> {
            (0..e)
                .map(|i| t.clone().narrow(0, i, 1).reshape([rows, 256]))
                .collect()
        };
        let (lhs_e, rhs_e) = (split(&lhs, B), split(&rhs, 256));
        let mut batched = || {
            lhs.clone().matmul(rhs.clone()).into_data();
        };
        let mut separate = || {
            for (l, r) in lhs_e.iter().zip(&rhs_e) {
                l.clone().matmul(r.clone()).into_data();
            }
        };
        let (separate_s, batched_s, ratio) = common::paired(2.0, &mut separate, &mut batched);
        let gflop = 2.0 * (B * 256 * 256 * e) as f64 / 1e9;
        println!(
            "[ratio] {GROUP}: layer product {B}×256×256: E = {e}: batched {:.0} GFLOP/s, \
             separate {:.0} GFLOP/s; {ratio:.2}× separate products (median over alternating rounds)",
            gflop / batched_s,
            gflop / separate_s,
        );
    }
}

/// E members of E settings (every float per-member key of member e scaled by 1 − 0.01·e)
/// against the E seeds of one setting, both batched: what the per-member columns cost.
fn settings_cost(
    kind: &str,
    seeds: &[toml::Value],
    dims: AgentDims,
    norm: &InputNormalizer,
    device: &burn::tensor::Device,
    batches: &[Batch],
    same_setting: &mut dyn FnMut(),
) {
    let keys = batched::per_member_keys(kind).unwrap_or_default();
    if keys.is_empty() {
        return;
    }
    let tables: Vec<toml::Value> = seeds
        .iter()
        .enumerate()
        .map(|(e, t)| {
            let mut t = registry::resolve_config(kind, t.clone()).expect("config");
            let table = t.as_table_mut().expect("a table");
            for key in keys {
                if let Some(toml::Value::Float(v)) = table.get_mut(*key) {
                    *v *= 1.0 - 0.01 * e as f64;
                }
            }
            t
        })
        .collect();
    let mut stacked = batched::build(kind, &tables, dims, norm.clone(), device).expect("stack");
    let mut settings = || {
        for m in stacked.update(batches).expect("update") {
            m.read().expect("read");
        }
    };
    // Half the budget: a ratio near 1 needs fewer rounds, and a GPU check has little time.
    let (seeds_s, settings_s, ratio) = common::paired(BUDGET_S / 2.0, same_setting, &mut settings);
    println!(
        "[ratio] {GROUP}: {kind}: E = {}: members of {} settings {:.2} ms per batched update, \
         of one setting {:.2} ms; {ratio:.2}× the one setting's speed (median over alternating \
         rounds)",
        seeds.len(),
        seeds.len(),
        settings_s * 1e3,
        seeds_s * 1e3,
    );
}

fn main() {
    let chosen = common::bench_device(GROUP);
    let device = chosen.device.clone();
    let gpu = chosen.backend != "cpu";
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
    // CPU only: on wgpu the product is one more launch in a lazily fused queue, and what the
    // paired timing measures there is not the product (lavapipe gave an impossible 1 TFLOP/s).
    if !gpu {
        layer_products(&device, &members);
    }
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
            let (single_s, batched_s, per_round) =
                common::paired(BUDGET_S, &mut separate, &mut batched);
            // Member-updates/s: E per batched update against one per separate update.
            let ratio = e as f64 * per_round;
            let bar = match (e, gpu) {
                (8, false) => format!("; bar ≥ 1.3× (CPU): {}", common::pass(ratio >= 1.3)),
                (8, true) => format!("; bar ≥ 4× (GPU): {}", common::pass(ratio >= 4.0)),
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
            if e == 8 {
                settings_cost(
                    kind,
                    &tables,
                    dims,
                    &norm,
                    &device,
                    &batches[..e],
                    &mut batched,
                );
            }
        }
    }
}
