//! "It learns": each agent, trained offline on a one-step contextual bandit whose best action
//! depends on the state (a*(s) = (0.8·s₀, −0.8·s₁), r = −‖a − a*(s)‖², s ~ U[−1, 1]³), must
//! act far better than the best state-independent action (a = 0, regret E‖a*‖² ≈ 0.43) and
//! than the behaviour policy that collected the data. IQL and TD3+BC learn from uniformly
//! random actions, so they have to find a* through their critics; BC clones noisy expert
//! actions. A goal-conditioned IQL variant must reach the commanded goal (r = −‖a − g‖²),
//! which it can only do by reading its goal input. Tiny networks, batch 64, fixed seeds.

use burn::tensor::Device;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use subgoal::agents::bc::{Bc, BcConfig, BcLoss};
use subgoal::agents::iql::{Iql, IqlConfig};
use subgoal::agents::td3_bc::{Td3Bc, Td3BcConfig};
use subgoal::agents::{Agent, AgentDims, Batch};
use subgoal::nn::mlp::MlpConfig;
use subgoal::nn::normalizer::InputNormalizer;

const OBS: usize = 3;
const ACT: usize = 2;
const GOAL: usize = 2;
const N: usize = 4096;
const BATCH: usize = 64;
const EVAL: usize = 512;

fn tiny() -> MlpConfig {
    MlpConfig::new(&[32, 32])
}

/// What the best action is for a row: a function of the state, or the goal itself.
#[derive(Clone, Copy)]
enum Task {
    State,
    Goal,
}

impl Task {
    fn target(self, s: &[f32], g: Option<&[f32]>) -> [f32; ACT] {
        match self {
            Task::State => [0.8 * s[0], -0.8 * s[1]],
            Task::Goal => {
                let g = g.expect("goal task");
                [g[0], g[1]]
            }
        }
    }

    fn goal_dim(self) -> usize {
        match self {
            Task::State => 0,
            Task::Goal => GOAL,
        }
    }
}

struct Data {
    task: Task,
    obs: Vec<f32>,
    goals: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// `noise`: None for uniformly random behaviour, Some(σ) for expert actions plus N(0, σ²).
fn collect(task: Task, noise: Option<f32>, rng: &mut SmallRng) -> Data {
    let gd = task.goal_dim();
    let obs: Vec<f32> = (0..N * OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
    let goals: Vec<f32> = (0..N * gd).map(|_| rng.random_range(-0.8..0.8)).collect();
    let mut actions = Vec::with_capacity(N * ACT);
    let mut rewards = Vec::with_capacity(N);
    for i in 0..N {
        let g = (gd > 0).then(|| &goals[i * gd..(i + 1) * gd]);
        let best = task.target(&obs[i * OBS..(i + 1) * OBS], g);
        let a: Vec<f32> = match noise {
            None => (0..ACT).map(|_| rng.random_range(-1.0..1.0)).collect(),
            Some(sigma) => best
                .iter()
                .map(|b| {
                    let z: f32 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng);
                    (b + sigma * z).clamp(-1.0, 1.0)
                })
                .collect(),
        };
        rewards.push(-sq_dist(&a, &best));
        actions.extend(a);
    }
    Data {
        task,
        obs,
        goals,
        actions,
        rewards,
    }
}

fn dims(task: Task) -> AgentDims {
    AgentDims {
        obs_dim: OBS,
        act_dim: ACT,
        goal_dim: task.goal_dim(),
    }
}

fn normalizer(d: &Data) -> InputNormalizer {
    let gd = d.task.goal_dim();
    InputNormalizer::from_dataset(&d.obs, OBS, (gd > 0).then_some((&d.goals[..], gd))).unwrap()
}

fn sample(d: &Data, rng: &mut SmallRng) -> Batch {
    let gd = d.task.goal_dim();
    let mut b = Batch {
        batch_size: BATCH,
        obs_dim: OBS,
        act_dim: ACT,
        goal_dim: gd,
        ..Batch::default()
    };
    let mut goals = Vec::new();
    for _ in 0..BATCH {
        let i = rng.random_range(0..N);
        b.obs.extend_from_slice(&d.obs[i * OBS..(i + 1) * OBS]);
        b.actions
            .extend_from_slice(&d.actions[i * ACT..(i + 1) * ACT]);
        b.rewards.push(d.rewards[i]);
        goals.extend_from_slice(&d.goals[i * gd..(i + 1) * gd]);
    }
    // One-step episodes: every transition is terminal, s' is never bootstrapped from.
    b.next_obs = b.obs.clone();
    b.masks = vec![0.0; BATCH];
    b.goals = (gd > 0).then_some(goals);
    b
}

fn train(agent: &mut dyn Agent, d: &Data, steps: usize, seed: u64) {
    let mut rng = SmallRng::seed_from_u64(seed);
    for step in 0..steps {
        let m = agent.update(&sample(d, &mut rng)).unwrap();
        if step % 500 == 499 {
            let v = m.read().unwrap();
            assert!(
                v.0.iter().all(|(_, x)| x.is_finite()),
                "{}: {v:?}",
                agent.name()
            );
        }
    }
}

/// (agent regret, best-constant regret, behaviour regret) on fresh states.
fn regrets(agent: &dyn Agent, d: &Data) -> (f32, f32, f32) {
    let mut rng = SmallRng::seed_from_u64(12345);
    let gd = d.task.goal_dim();
    let obs: Vec<f32> = (0..EVAL * OBS)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let goals: Vec<f32> = (0..EVAL * gd)
        .map(|_| rng.random_range(-0.8..0.8))
        .collect();
    let actions = agent
        .act(&obs, (gd > 0).then_some(&goals[..]), true)
        .unwrap();
    let (mut ours, mut constant) = (0.0, 0.0);
    for i in 0..EVAL {
        let g = (gd > 0).then(|| &goals[i * gd..(i + 1) * gd]);
        let best = d.task.target(&obs[i * OBS..(i + 1) * OBS], g);
        ours += sq_dist(&actions[i * ACT..(i + 1) * ACT], &best);
        constant += sq_dist(&[0.0; ACT], &best);
    }
    let behaviour = -d.rewards.iter().sum::<f32>() / N as f32;
    (ours / EVAL as f32, constant / EVAL as f32, behaviour)
}

/// Regret below a quarter of the best constant action's, and below `behaviour_factor` times
/// the behaviour policy's (a quarter for the RL agents, whose data are random; a half for BC,
/// which can at best recover the mean of its noisy expert).
fn assert_learns(agent: &dyn Agent, d: &Data, label: &str, behaviour_factor: f32) {
    let (ours, constant, behaviour) = regrets(agent, d);
    println!(
        "{label}: regret {ours:.4} vs best constant action {constant:.4} and behaviour {behaviour:.4}"
    );
    assert!(
        ours < 0.25 * constant,
        "{label}: regret {ours} is not well below the best constant action's {constant}"
    );
    assert!(
        ours < behaviour_factor * behaviour,
        "{label}: regret {ours} is not well below the behaviour's {behaviour}"
    );
}

#[test]
fn bc_clones_noisy_expert_actions() {
    let data = collect(Task::State, Some(0.2), &mut SmallRng::seed_from_u64(1));
    for loss in [BcLoss::Mse, BcLoss::GaussianNll] {
        let c = BcConfig {
            loss,
            actor: tiny(),
            // A faster rate than CORL's 3e-4 for the test's 1000 steps.
            lr: 1e-3,
            seed: 1,
        };
        let mut agent = Bc::new(c, dims(Task::State), normalizer(&data), &Device::flex()).unwrap();
        train(&mut agent, &data, 1000, 2);
        assert_learns(&agent, &data, &format!("bc {loss:?}"), 0.5);
    }
}

#[test]
fn iql_finds_the_best_actions_in_random_data() {
    let data = collect(Task::State, None, &mut SmallRng::seed_from_u64(3));
    let c = IqlConfig {
        actor: tiny(),
        critic: tiny(),
        value: tiny(),
        seed: 3,
        ..IqlConfig::default()
    };
    let mut agent = Iql::new(c, dims(Task::State), normalizer(&data), &Device::flex()).unwrap();
    train(&mut agent, &data, 2000, 4);
    assert_learns(&agent, &data, "iql", 0.25);
}

#[test]
fn goal_conditioned_iql_reaches_the_commanded_goal() {
    let data = collect(Task::Goal, None, &mut SmallRng::seed_from_u64(5));
    let c = IqlConfig {
        actor: tiny(),
        critic: tiny(),
        value: tiny(),
        seed: 5,
        ..IqlConfig::default()
    };
    let mut agent = Iql::new(c, dims(Task::Goal), normalizer(&data), &Device::flex()).unwrap();
    train(&mut agent, &data, 2000, 6);
    assert_learns(&agent, &data, "goal-conditioned iql", 0.25);
}

#[test]
fn td3_bc_finds_the_best_actions_in_random_data() {
    let data = collect(Task::State, None, &mut SmallRng::seed_from_u64(7));
    let c = Td3BcConfig {
        actor: tiny(),
        critic: tiny(),
        seed: 7,
        ..Td3BcConfig::default()
    };
    let mut agent = Td3Bc::new(c, dims(Task::State), normalizer(&data), &Device::flex()).unwrap();
    train(&mut agent, &data, 2000, 8);
    assert_learns(&agent, &data, "td3_bc", 0.25);
}
