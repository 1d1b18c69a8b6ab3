//! Per-update losses against a reference implementation on identical weights and batches.
//!
//! `tests/fixtures/losses/<agent>.json` holds an agent's config, a batch, the agent's initial
//! parameters (named, as `Agent::named_params` lists them) and, under `reference`, the losses
//! of three consecutive updates as `tools/reference_losses.py` computes them: a PyTorch
//! transcription of CORL's loss functions and optimizers (written for this check, not CORL's
//! code), fed these weights and this batch. Agreement over three updates checks the losses
//! and, through the second and third, the gradients and the Adam steps.
//!
//! To remake the fixtures (after a change to an agent's initialisation or to the fixture
//! cases): `SUBGOAL_RECORD_LOSS_INPUTS=1 cargo test --release --test reference_losses`, then
//! `python3 tools/reference_losses.py` (needs torch).

use burn::tensor::Device;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};
use std::path::PathBuf;
use subgoal::agents::{Agent, AgentDims, Batch, registry};
use subgoal::nn::inspect::NamedParam;
use subgoal::nn::normalizer::InputNormalizer;

const DIMS: AgentDims = AgentDims {
    obs_dim: 3,
    act_dim: 2,
    goal_dim: 0,
};
const ROWS: usize = 16;
const UPDATES: usize = 3;

fn fixture(agent: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/losses/{agent}.json"))
}

/// The fixture cases: small networks, rates of 1e-2 (so each update moves the losses by far
/// more than the tolerance, and a gradient in a wrong direction shows), the noise a reference
/// could not replay switched off (TD3+BC's target-policy smoothing), the rest at defaults.
fn case(agent: &str) -> toml::Value {
    let text = match agent {
        "iql" => {
            "seed = 3\nactor_lr_cosine_steps = 10\nactor_lr = 1e-2\ncritic_lr = 1e-2\n\
             value_lr = 1e-2\nactor = { hidden = [8, 8] }\ncritic = { hidden = [8, 8] }\n\
             value = { hidden = [8, 8] }"
        }
        "td3_bc" => {
            "seed = 3\npolicy_noise = 0.0\npolicy_freq = 2\nactor_lr = 1e-2\n\
             critic_lr = 1e-2\nactor = { hidden = [8, 8] }\ncritic = { hidden = [8, 8] }"
        }
        "awr" => {
            "seed = 3\nactor_lr = 1e-2\nvalue_lr = 1e-2\nactor = { hidden = [8, 8] }\n\
             value = { hidden = [8, 8] }"
        }
        other => panic!("no fixture case for {other}"),
    };
    toml::from_str(text).unwrap()
}

fn batch() -> Batch {
    let mut rng = SmallRng::seed_from_u64(11);
    let mut uniform = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    };
    let (o, a) = (DIMS.obs_dim, DIMS.act_dim);
    let masks = (0..ROWS)
        .map(|i| if i % 5 == 4 { 0.0 } else { 1.0 })
        .collect();
    Batch {
        obs: uniform(ROWS * o, -1.5, 1.5),
        actions: uniform(ROWS * a, -0.9, 0.9),
        rewards: uniform(ROWS, -1.0, 1.0),
        next_obs: uniform(ROWS * o, -1.5, 1.5),
        masks,
        returns: Some(uniform(ROWS, -3.0, 3.0)),
        goals: None,
        next_goals: None,
        batch_size: ROWS,
        obs_dim: o,
        act_dim: a,
        goal_dim: 0,
    }
}

fn build(agent: &str) -> Box<dyn Agent> {
    let norm = InputNormalizer::identity(DIMS.obs_dim, 0);
    registry::build(agent, case(agent), DIMS, norm, &Device::flex()).unwrap()
}

/// The metric names the reference reports for `agent`.
fn compared(agent: &str) -> &'static [&'static str] {
    match agent {
        "iql" => &["value_loss", "critic_loss", "actor_loss"],
        "td3_bc" => &["critic_loss", "actor_loss"],
        "awr" => &["value_loss", "actor_loss"],
        _ => unreachable!(),
    }
}

fn record_inputs(agent: &str) {
    let a = build(agent);
    let b = batch();
    let config: Value = serde_json::to_value(case(agent)).unwrap();
    let text = serde_json::to_string_pretty(&json!({
        "agent": agent,
        "config": config,
        "dims": { "obs": DIMS.obs_dim, "act": DIMS.act_dim },
        "updates": UPDATES,
        "batch": {
            "obs": b.obs, "actions": b.actions, "rewards": b.rewards,
            "next_obs": b.next_obs, "masks": b.masks, "returns": b.returns,
        },
        "params": a.named_params(),
    }))
    .unwrap();
    std::fs::create_dir_all(fixture(agent).parent().unwrap()).unwrap();
    std::fs::write(fixture(agent), text).unwrap();
}

fn check(agent: &str) {
    if std::env::var_os("SUBGOAL_RECORD_LOSS_INPUTS").is_some() {
        record_inputs(agent);
        return;
    }
    let path = fixture(agent);
    let f: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let mut a = build(agent);
    // The networks are the ones the reference ran: same initialisation, same weights.
    let recorded: Vec<NamedParam> = serde_json::from_value(f["params"].clone()).unwrap();
    assert_eq!(
        a.named_params(),
        recorded,
        "{agent}: the initial weights differ from {}'s; remake the fixture (module docs)",
        path.display()
    );
    let reference = f["reference"].as_array().unwrap_or_else(|| {
        panic!(
            "{}: no `reference` losses; run tools/reference_losses.py",
            path.display()
        )
    });
    assert_eq!(reference.len(), UPDATES);
    let b = batch();
    for (k, want) in reference.iter().enumerate() {
        let got = a.update(&b).unwrap().read().unwrap();
        for &name in compared(agent) {
            // TD3+BC's actor steps every second update; the reference reports it where it ran.
            let Some(w) = want.get(name).and_then(Value::as_f64) else {
                continue;
            };
            let g = got
                .get(name)
                .unwrap_or_else(|| panic!("{agent}: no metric {name}")) as f64;
            assert!(
                (g - w).abs() <= 2e-5 * w.abs().max(1.0),
                "{agent} update {}: {name} {g} vs the reference's {w}",
                k + 1
            );
        }
    }
}

#[test]
fn iql_losses_match_the_reference_over_three_updates() {
    check("iql");
}

#[test]
fn td3_bc_losses_match_the_reference_over_three_updates() {
    check("td3_bc");
}

#[test]
fn awr_losses_match_the_reference_over_three_updates() {
    check("awr");
}
