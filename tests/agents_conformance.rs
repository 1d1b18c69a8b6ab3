//! The conformance harness every agent passes: finite metrics, every network (targets
//! included) moves under updates, save → load gives identical actions, actions have the
//! right shape and lie in [-1, 1], and bad input is an `Err`, not a panic. Each agent runs
//! plain and goal-conditioned, on burn flex, with tiny networks: BC, IQL, TD3+BC, CQL (three
//! variants), BCQ and AWR.

use burn::tensor::Device;
use rand::SeedableRng;
use rand::rngs::SmallRng;
use subgoal::agents::awr::Awr;
use subgoal::agents::bc::{Bc, BcConfig, BcLoss};
use subgoal::agents::bcq::{Bcq, BcqConfig};
use subgoal::agents::cql::{Cql, CqlConfig};
use subgoal::agents::iql::{Iql, IqlConfig};
use subgoal::agents::td3::{Td3, Td3Config};
use subgoal::agents::td3_bc::{Td3Bc, Td3BcConfig};
use subgoal::agents::{Agent, AgentDims, Batch};
use subgoal::nn::mlp::MlpConfig;
use subgoal::nn::normalizer::InputNormalizer;

#[path = "common/agent_fixtures.rs"]
mod fixtures;
use fixtures::*;

type Make = fn(AgentDims, InputNormalizer, u64) -> Box<dyn Agent>;

fn cases() -> Vec<(&'static str, Make)> {
    vec![
        ("bc_mse", |d, n, seed| {
            Box::new(
                Bc::new(
                    BcConfig {
                        actor: tiny(),
                        seed,
                        ..BcConfig::default()
                    },
                    d,
                    n,
                    &Device::flex(),
                )
                .unwrap(),
            )
        }),
        ("bc_nll", |d, n, seed| {
            let c = BcConfig {
                loss: BcLoss::GaussianNll,
                actor: tiny(),
                seed,
                ..BcConfig::default()
            };
            Box::new(Bc::new(c, d, n, &Device::flex()).unwrap())
        }),
        ("iql", |d, n, seed| {
            let c = IqlConfig {
                actor: tiny(),
                critic: tiny(),
                value: tiny(),
                seed,
                ..IqlConfig::default()
            };
            Box::new(Iql::new(c, d, n, &Device::flex()).unwrap())
        }),
        ("iql_deterministic", |d, n, seed| {
            let c = IqlConfig {
                actor: tiny(),
                critic: tiny(),
                value: tiny(),
                deterministic_actor: true,
                seed,
                ..IqlConfig::default()
            };
            Box::new(Iql::new(c, d, n, &Device::flex()).unwrap())
        }),
        ("td3_bc", |d, n, seed| {
            let c = Td3BcConfig {
                actor: tiny(),
                critic: tiny(),
                seed,
                ..Td3BcConfig::default()
            };
            Box::new(Td3Bc::new(c, d, n, &Device::flex()).unwrap())
        }),
        ("td3", |d, n, seed| {
            let c = Td3Config {
                actor: tiny(),
                critic: tiny(),
                seed,
                ..Td3Config::default()
            };
            Box::new(Td3::new(c, d, n, &Device::flex()).unwrap())
        }),
        ("cql", |d, n, seed| {
            Box::new(Cql::new(cql_config(seed), d, n, &Device::flex()).unwrap())
        }),
        ("cql_lagrange_max_backup", |d, n, seed| {
            let c = CqlConfig {
                lagrange: true,
                target_action_gap: 5.0,
                max_target_backup: true,
                importance_sample: false,
                reward_scale: 10.0,
                reward_bias: -5.0,
                bc_steps: 2,
                ..cql_config(seed)
            };
            Box::new(Cql::new(c, d, n, &Device::flex()).unwrap())
        }),
        // τ 0.05: with the default 0.005 the target perturbation network moves by less than
        // the 1e-6 the norm check resolves in six steps.
        ("cql_fixed_alpha_backup_entropy", |d, n, seed| {
            let c = CqlConfig {
                automatic_entropy_tuning: false,
                alpha_multiplier: 0.2,
                backup_entropy: true,
                clip_diff_min: Some(-10.0),
                clip_diff_max: Some(10.0),
                ..cql_config(seed)
            };
            Box::new(Cql::new(c, d, n, &Device::flex()).unwrap())
        }),
        ("bcq", |d, n, seed| {
            Box::new(
                Bcq::new(
                    BcqConfig {
                        tau: 0.05,
                        ..bcq_config(seed)
                    },
                    d,
                    n,
                    &Device::flex(),
                )
                .unwrap(),
            )
        }),
        ("awr", |d, n, seed| {
            Box::new(Awr::new(awr_config(seed), d, n, &Device::flex()).unwrap())
        }),
    ]
}

#[test]
fn every_agent_has_finite_metrics_and_every_network_moves() {
    for (name, make) in cases() {
        for dims in [PLAIN, GOAL] {
            let mut rng = SmallRng::seed_from_u64(11);
            let norm = normalizer(&mut rng, dims);
            let mut agent = make(dims, norm, 1);
            assert_eq!(agent.dims(), dims);
            let before = agent.param_norms();
            for step in 0..6 {
                let metrics = agent.update(&random_batch(&mut rng, dims, BATCH)).unwrap();
                assert!(!metrics.is_empty(), "{name}: no metrics");
                let values = metrics.read().unwrap();
                for (k, v) in &values.0 {
                    assert!(v.is_finite(), "{name} step {step}: metric {k} = {v}");
                }
            }
            assert_eq!(agent.steps(), 6);
            let after = agent.param_norms();
            assert_eq!(before.len(), after.len());
            for ((net, a), (_, b)) in before.iter().zip(&after) {
                assert!(
                    b.is_finite() && (a - b).abs() > 1e-6,
                    "{name} ({dims:?}): `{net}` did not move ({a} → {b})"
                );
            }
        }
    }
}

#[test]
fn actions_have_the_batch_shape_and_stay_in_bounds() {
    for (name, make) in cases() {
        for dims in [PLAIN, GOAL] {
            let mut rng = SmallRng::seed_from_u64(5);
            let mut agent = make(dims, normalizer(&mut rng, dims), 2);
            for _ in 0..3 {
                agent.update(&random_batch(&mut rng, dims, BATCH)).unwrap();
            }
            // Far-out observations push pre-activations hard into saturation.
            let (mut obs, goals) = obs_and_goals(&mut rng, dims, 7);
            obs[0] = 1e4;
            obs[dims.obs_dim] = -1e4;
            for deterministic in [true, false] {
                let a = agent.act(&obs, goals.as_deref(), deterministic).unwrap();
                assert_eq!(a.len(), 7 * dims.act_dim, "{name}");
                assert!(
                    a.iter().all(|x| x.is_finite() && (-1.0..=1.0).contains(x)),
                    "{name}: {a:?}"
                );
            }
            let det = agent.act(&obs, goals.as_deref(), true).unwrap();
            assert_eq!(
                det,
                agent.act(&obs, goals.as_deref(), true).unwrap(),
                "{name}: deterministic acting repeats"
            );
            let sto = agent.act(&obs, goals.as_deref(), false).unwrap();
            // Deterministic policies without exploration noise return their mode either way.
            let noisy = !matches!(name, "bc_mse" | "iql_deterministic");
            assert_eq!(
                det != sto,
                noisy,
                "{name}: stochastic acting adds noise exactly when the policy has some"
            );
            // One row behaves like a batch of one.
            let one = agent
                .act(
                    &obs[..dims.obs_dim],
                    goals.as_ref().map(|g| &g[..dims.goal_dim]),
                    true,
                )
                .unwrap();
            assert!(
                one.iter().zip(&det).all(|(a, b)| (a - b).abs() < 1e-5),
                "{name}: row 0 alone {one:?} vs {det:?}"
            );
        }
    }
}

#[test]
fn save_then_load_gives_identical_actions() {
    for (name, make) in cases() {
        for dims in [PLAIN, GOAL] {
            let mut rng = SmallRng::seed_from_u64(21);
            let mut agent = make(dims, normalizer(&mut rng, dims), 3);
            for _ in 0..5 {
                agent.update(&random_batch(&mut rng, dims, BATCH)).unwrap();
            }
            let dir = scratch(&format!("{name}-{}", dims.goal_dim));
            agent.save(&dir).unwrap();
            // Saving again over an existing checkpoint replaces it and leaves no temp folders.
            agent.save(&dir).unwrap();
            let parent = dir.parent().unwrap();
            let leftovers = std::fs::read_dir(parent)
                .unwrap()
                .filter_map(|e| e.ok())
                .filter(|e| {
                    e.file_name()
                        .to_string_lossy()
                        .starts_with(&format!(".{}.", dir.file_name().unwrap().to_string_lossy()))
                })
                .count();
            assert_eq!(leftovers, 0, "{name}: temp folders left behind");

            // Another seed and another normaliser: everything must come from the checkpoint.
            let mut other = make(dims, normalizer(&mut rng, dims), 99);
            let (obs, goals) = obs_and_goals(&mut rng, dims, 9);
            let want = agent.act(&obs, goals.as_deref(), true).unwrap();
            assert_ne!(
                want,
                other.act(&obs, goals.as_deref(), true).unwrap(),
                "{name}: fresh agent differs"
            );
            other.load(&dir).unwrap();
            assert_eq!(
                want,
                other.act(&obs, goals.as_deref(), true).unwrap(),
                "{name}: loaded actions differ"
            );
            assert_eq!(other.steps(), agent.steps());
            let (pa, pb) = (agent.param_norms(), other.param_norms());
            assert_eq!(pa, pb, "{name}: every network (targets too) is restored");
            // The loaded agent keeps training.
            let m = other
                .update(&random_batch(&mut rng, dims, BATCH))
                .unwrap()
                .read()
                .unwrap();
            assert!(m.0.iter().all(|(_, v)| v.is_finite()));
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }
}

#[test]
fn from_checkpoint_rebuilds_the_agent_from_its_own_config() {
    let mut rng = SmallRng::seed_from_u64(4);
    let norm = normalizer(&mut rng, GOAL);
    let c = IqlConfig {
        actor: MlpConfig::new(&[16, 24]),
        critic: tiny(),
        value: tiny(),
        ..IqlConfig::default()
    };
    let mut agent = Iql::new(c, GOAL, norm, &Device::flex()).unwrap();
    agent.update(&random_batch(&mut rng, GOAL, BATCH)).unwrap();
    let dir = scratch("from-checkpoint");
    agent.save(&dir).unwrap();
    let back = Iql::from_checkpoint(&dir, &Device::flex()).unwrap();
    let (obs, goals) = obs_and_goals(&mut rng, GOAL, 4);
    assert_eq!(
        agent.act(&obs, goals.as_deref(), true).unwrap(),
        back.act(&obs, goals.as_deref(), true).unwrap()
    );
    assert_eq!(back.config().actor.hidden, vec![16, 24]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_is_an_error_that_names_the_field() {
    let mut rng = SmallRng::seed_from_u64(8);
    for (name, make) in cases() {
        let mut agent = make(GOAL, normalizer(&mut rng, GOAL), 0);
        let good = random_batch(&mut rng, GOAL, 8);

        let mut b = good.clone();
        b.obs.pop();
        let e = agent.update(&b).unwrap_err().to_string();
        assert!(
            e.contains("`obs`") && e.contains(name.split('_').next().unwrap()),
            "{name}: {e}"
        );

        let mut b = good.clone();
        b.goals = None;
        assert!(
            agent
                .update(&b)
                .unwrap_err()
                .to_string()
                .contains("`goals`"),
            "{name}"
        );

        let e = agent
            .update(&random_batch(&mut rng, PLAIN, 8))
            .unwrap_err()
            .to_string();
        assert!(e.contains("goal_dim"), "{name}: {e}");

        let (obs, goals) = obs_and_goals(&mut rng, GOAL, 2);
        assert!(
            agent
                .act(&obs[1..], goals.as_deref(), true)
                .unwrap_err()
                .to_string()
                .contains("`obs`")
        );
        assert!(
            agent
                .act(&obs, None, true)
                .unwrap_err()
                .to_string()
                .contains("`goals`")
        );
        assert!(
            agent
                .act(&obs, Some(&[0.0; 3]), true)
                .unwrap_err()
                .to_string()
                .contains("`goals`")
        );
        assert_eq!(agent.steps(), 0, "{name}: failed updates take no step");
    }
}

#[test]
fn loading_a_foreign_checkpoint_is_an_error_and_changes_nothing() {
    let mut rng = SmallRng::seed_from_u64(9);
    let norm = normalizer(&mut rng, PLAIN);
    let mut iql = cases()[2].1(PLAIN, norm.clone(), 0);
    iql.update(&random_batch(&mut rng, PLAIN, BATCH)).unwrap();
    let dir = scratch("foreign");
    iql.save(&dir).unwrap();

    let mut td3 = cases()[4].1(PLAIN, norm.clone(), 0);
    let e = td3.load(&dir).unwrap_err().to_string();
    assert!(
        e.contains("`iql` checkpoint") && e.contains("agent.json"),
        "{e}"
    );

    let wide = IqlConfig {
        actor: MlpConfig::new(&[64, 64]),
        critic: tiny(),
        value: tiny(),
        ..IqlConfig::default()
    };
    let mut other = Iql::new(wide, PLAIN, norm.clone(), &Device::flex()).unwrap();
    let (obs, _) = obs_and_goals(&mut rng, PLAIN, 3);
    let before = other.act(&obs, None, true).unwrap();
    let e = other.load(&dir).unwrap_err().to_string();
    assert!(e.contains("config.actor"), "{e}");
    assert_eq!(before, other.act(&obs, None, true).unwrap());

    let mut goal_iql = cases()[2].1(GOAL, normalizer(&mut rng, GOAL), 0);
    assert!(
        goal_iql
            .load(&dir)
            .unwrap_err()
            .to_string()
            .contains("dims")
    );
    assert!(iql.load(&dir.join("missing")).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn configs_reject_unknown_keys_and_out_of_range_values() {
    let e = toml::from_str::<IqlConfig>("expectile = 0.9\nbetta = 3.0\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("betta"), "{e}");
    let c: IqlConfig = toml::from_str("expectile = 0.9\n[actor]\nhidden = [64]\n").unwrap();
    assert_eq!(
        (c.expectile, c.beta, c.actor.hidden.clone()),
        (0.9, 3.0, vec![64])
    );
    assert!(toml::from_str::<Td3BcConfig>("alpah = 2.5").is_err());
    assert!(toml::from_str::<BcConfig>("loss = \"huber\"").is_err());
    let norm = InputNormalizer::identity(5, 0);
    let e = Iql::new(
        IqlConfig {
            expectile: 1.0,
            ..IqlConfig::default()
        },
        PLAIN,
        norm.clone(),
        &Device::flex(),
    );
    assert!(e.err().unwrap().to_string().contains("expectile"));
    let e = Td3Bc::new(
        Td3BcConfig {
            policy_freq: 0,
            ..Td3BcConfig::default()
        },
        PLAIN,
        norm.clone(),
        &Device::flex(),
    );
    assert!(e.err().unwrap().to_string().contains("policy_freq"));
    let e = Bc::new(BcConfig::default(), GOAL, norm, &Device::flex());
    assert!(e.err().unwrap().to_string().contains("normaliser"));
}

#[test]
fn training_resumes_from_a_checkpoint_exactly_on_the_cpu() {
    // Every agent saves its Adam moments and draws update k's noise from a stream seeded by
    // (seed, k), so the resumed agent takes exactly the steps the original would have taken.
    for (name, make) in cases() {
        let mut rng = SmallRng::seed_from_u64(31);
        let norm = normalizer(&mut rng, GOAL);
        let mut agent = make(GOAL, norm.clone(), 4);
        for _ in 0..4 {
            agent.update(&random_batch(&mut rng, GOAL, BATCH)).unwrap();
        }
        let dir = scratch(&format!("resume-{name}"));
        agent.save(&dir).unwrap();
        let mut resumed = make(GOAL, norm, 5);
        resumed.load(&dir).unwrap();
        let next: Vec<Batch> = (0..3)
            .map(|_| random_batch(&mut rng, GOAL, BATCH))
            .collect();
        for b in &next {
            agent.update(b).unwrap();
            resumed.update(b).unwrap();
        }
        let (obs, goals) = obs_and_goals(&mut rng, GOAL, 5);
        assert_eq!(
            agent.act(&obs, goals.as_deref(), true).unwrap(),
            resumed.act(&obs, goals.as_deref(), true).unwrap(),
            "{name}: resumed training diverged"
        );
        assert_eq!(agent.param_norms(), resumed.param_norms(), "{name}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn updates_are_deterministic_under_a_seed() {
    // The updates run parts of their work on two threads; the result must not depend on it.
    for (name, make) in cases() {
        let run = || {
            let mut rng = SmallRng::seed_from_u64(41);
            let mut agent = make(GOAL, normalizer(&mut rng, GOAL), 6);
            for _ in 0..4 {
                agent.update(&random_batch(&mut rng, GOAL, BATCH)).unwrap();
            }
            let (obs, goals) = obs_and_goals(&mut rng, GOAL, 5);
            (
                agent.act(&obs, goals.as_deref(), true).unwrap(),
                agent.param_norms(),
            )
        };
        assert_eq!(run(), run(), "{name}");
    }
}
