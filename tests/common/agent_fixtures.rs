//! Fixtures shared by the agent test binaries: tiny networks, dims, random batches and
//! normalisers, scratch folders. Each binary uses a subset.
#![allow(dead_code)]

use rand::Rng;
use rand::rngs::SmallRng;
use std::path::PathBuf;
use subgoal::agents::awr::AwrConfig;
use subgoal::agents::bcq::BcqConfig;
use subgoal::agents::cql::CqlConfig;
use subgoal::agents::{AgentDims, Batch};
use subgoal::nn::mlp::MlpConfig;
use subgoal::nn::normalizer::InputNormalizer;

pub const PLAIN: AgentDims = AgentDims {
    obs_dim: 5,
    act_dim: 3,
    goal_dim: 0,
};
pub const GOAL: AgentDims = AgentDims {
    obs_dim: 5,
    act_dim: 3,
    goal_dim: 2,
};
pub const BATCH: usize = 64;

pub fn tiny() -> MlpConfig {
    MlpConfig::new(&[32, 32])
}

pub fn cql_config(seed: u64) -> CqlConfig {
    CqlConfig {
        actor: tiny(),
        critic: tiny(),
        seed,
        ..CqlConfig::default()
    }
}

pub fn bcq_config(seed: u64) -> BcqConfig {
    BcqConfig {
        actor: tiny(),
        critic: tiny(),
        vae: tiny(),
        seed,
        ..BcqConfig::default()
    }
}

pub fn awr_config(seed: u64) -> AwrConfig {
    AwrConfig {
        actor: tiny(),
        value: tiny(),
        seed,
        ..AwrConfig::default()
    }
}

pub fn uniform(rng: &mut SmallRng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

pub fn random_batch(rng: &mut SmallRng, d: AgentDims, b: usize) -> Batch {
    Batch {
        obs: uniform(rng, b * d.obs_dim, -2.0, 3.0),
        actions: uniform(rng, b * d.act_dim, -1.0, 1.0),
        rewards: uniform(rng, b, -1.0, 1.0),
        next_obs: uniform(rng, b * d.obs_dim, -2.0, 3.0),
        masks: (0..b)
            .map(|_| if rng.random_bool(0.1) { 0.0 } else { 1.0 })
            .collect(),
        goals: (d.goal_dim > 0).then(|| uniform(rng, b * d.goal_dim, -1.0, 1.0)),
        next_goals: None,
        batch_size: b,
        obs_dim: d.obs_dim,
        act_dim: d.act_dim,
        goal_dim: d.goal_dim,
        returns: None,
    }
}

/// A non-trivial normaliser, so checkpoints must carry it for actions to match.
pub fn normalizer(rng: &mut SmallRng, d: AgentDims) -> InputNormalizer {
    let obs = uniform(rng, 50 * d.obs_dim, -2.0, 3.0);
    let goals = uniform(rng, 50 * d.goal_dim, -1.0, 1.0);
    InputNormalizer::from_dataset(
        &obs,
        d.obs_dim,
        (d.goal_dim > 0).then_some((&goals[..], d.goal_dim)),
    )
    .unwrap()
}

pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "subgoal-{}-{}-{name}",
        env!("CARGO_CRATE_NAME"),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

pub fn obs_and_goals(
    rng: &mut SmallRng,
    d: AgentDims,
    rows: usize,
) -> (Vec<f32>, Option<Vec<f32>>) {
    (
        uniform(rng, rows * d.obs_dim, -2.0, 3.0),
        (d.goal_dim > 0).then(|| uniform(rng, rows * d.goal_dim, -1.0, 1.0)),
    )
}
