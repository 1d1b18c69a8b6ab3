//! Batched multi-member training (`agents::batched`): E agents stacked into one model follow
//! E separate agents with the same seeds on the same batches (IQL with both actors, TD3+BC,
//! BC with both losses, AWR with per-row returns and with one-step targets, CQL, BCQ; plain
//! and goal-conditioned; also members of different settings, each with its own per-member
//! hyperparameters); members come back out exactly (weights, optimizer moments,
//! acting noise), also through checkpoints; bad input is an error.

use burn::tensor::Device;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use subgoal::agents::awr::AwrConfig;
use subgoal::agents::batched::{self, BatchedAgent};
use subgoal::agents::bc::{BcConfig, BcLoss};
use subgoal::agents::bcq::BcqConfig;
use subgoal::agents::cql::CqlConfig;
use subgoal::agents::iql::IqlConfig;
use subgoal::agents::td3_bc::Td3BcConfig;
use subgoal::agents::{Agent, AgentDims, Batch, registry};
use subgoal::nn::normalizer::InputNormalizer;

#[path = "common/agent_fixtures.rs"]
mod fixtures;
use fixtures::*;

fn iql_config(seed: u64, deterministic_actor: bool) -> IqlConfig {
    IqlConfig {
        actor: tiny(),
        critic: tiny(),
        value: tiny(),
        deterministic_actor,
        seed,
        ..IqlConfig::default()
    }
}

/// A case: (kind, its agent config table for a seed).
type Case = (&'static str, fn(u64) -> toml::Value);

/// The agent config table of each case.
fn cases() -> Vec<Case> {
    vec![
        ("iql", |s| {
            toml::Value::try_from(iql_config(s, false)).unwrap()
        }),
        ("iql", |s| {
            toml::Value::try_from(iql_config(s, true)).unwrap()
        }),
        ("td3_bc", |s| {
            toml::Value::try_from(Td3BcConfig {
                actor: tiny(),
                critic: tiny(),
                seed: s,
                ..Td3BcConfig::default()
            })
            .unwrap()
        }),
        ("bc", |s| bc_table(s, BcLoss::Mse)),
        ("bc", |s| bc_table(s, BcLoss::GaussianNll)),
        // Regresses on the batches' returns (`batches` attaches them for AWR).
        ("awr", |s| {
            toml::Value::try_from(AwrConfig {
                actor: tiny(),
                value: tiny(),
                seed: s,
                ..AwrConfig::default()
            })
            .unwrap()
        }),
        // The same without returns: one-step targets from each member's own V.
        (ONE_STEP_AWR, |s| {
            toml::Value::try_from(AwrConfig {
                actor: tiny(),
                value: tiny(),
                seed: s,
                ..AwrConfig::default()
            })
            .unwrap()
        }),
        ("cql", |s| {
            toml::Value::try_from(CqlConfig {
                actor: tiny(),
                critic: tiny(),
                n_actions: 3,
                seed: s,
                ..CqlConfig::default()
            })
            .unwrap()
        }),
        // The other branches: α' by dual descent, the max backup, BC warm-up then the
        // critic's actor loss, fixed α with the entropy backup, clipped gaps, raw (not
        // importance-sampled) values.
        ("cql", |s| {
            toml::Value::try_from(CqlConfig {
                actor: tiny(),
                critic: tiny(),
                n_actions: 2,
                lagrange: true,
                max_target_backup: true,
                bc_steps: 3,
                seed: s,
                ..CqlConfig::antmaze()
            })
            .unwrap()
        }),
        ("cql", |s| {
            toml::Value::try_from(CqlConfig {
                actor: tiny(),
                critic: tiny(),
                n_actions: 2,
                automatic_entropy_tuning: false,
                alpha_multiplier: 0.2,
                backup_entropy: true,
                importance_sample: false,
                clip_diff_min: Some(-1.0),
                clip_diff_max: Some(1.0),
                seed: s,
                ..CqlConfig::default()
            })
            .unwrap()
        }),
        ("bcq", |s| {
            toml::Value::try_from(BcqConfig {
                actor: tiny(),
                critic: tiny(),
                vae: tiny(),
                n_actions: 3,
                seed: s,
                ..BcqConfig::default()
            })
            .unwrap()
        }),
        // Members of different settings (a sweep's): every per-member key varies with the
        // seed, so each member must follow the separate agent of its own setting.
        ("iql", |s| {
            let k = setting(s);
            toml::Value::try_from(IqlConfig {
                discount: 0.9 + 0.01 * k,
                tau: 0.005 * k,
                expectile: 0.5 + 0.06 * k,
                beta: 0.5 * k,
                actor_lr: 1e-4 * k,
                critic_lr: 2e-4 * k,
                value_lr: 1.5e-4 * k,
                actor_lr_cosine_steps: Some(4 + s),
                ..iql_config(s, false)
            })
            .unwrap()
        }),
        ("td3_bc", |s| {
            let k = setting(s);
            toml::Value::try_from(Td3BcConfig {
                actor: tiny(),
                critic: tiny(),
                discount: 0.9 + 0.01 * k,
                tau: 0.005 * k,
                alpha: 0.5 * k,
                policy_noise: 0.05 * k,
                noise_clip: 0.1 * k,
                actor_lr: 1e-4 * k,
                critic_lr: 2e-4 * k,
                seed: s,
                ..Td3BcConfig::default()
            })
            .unwrap()
        }),
        ("bc", |s| {
            toml::Value::try_from(BcConfig {
                lr: 1e-4 * setting(s),
                actor: tiny(),
                seed: s,
                ..BcConfig::default()
            })
            .unwrap()
        }),
        (ONE_STEP_AWR, |s| {
            let k = setting(s);
            toml::Value::try_from(AwrConfig {
                actor: tiny(),
                value: tiny(),
                discount: 0.9 + 0.01 * k,
                beta: 0.5 * k,
                actor_lr: 1e-4 * k,
                value_lr: 2e-4 * k,
                seed: s,
                ..AwrConfig::default()
            })
            .unwrap()
        }),
        // CQL twice, so every per-member key is read on each branch it enters: α' by dual
        // descent with learnt α, then fixed α with the entropy backup. The clip bounds are
        // left out for some members (an unbounded side among bounded ones).
        ("cql", |s| {
            let k = setting(s);
            toml::Value::try_from(CqlConfig {
                n_actions: 2,
                lagrange: true,
                target_action_gap: -1.0 + 0.3 * k,
                clip_diff_min: (k != 6.0).then_some(0.2 * k - 1.0),
                clip_diff_max: (k % 2.0 == 1.0).then_some(0.5 + 0.25 * k),
                ..cql_varied(s)
            })
            .unwrap()
        }),
        ("cql", |s| {
            let k = setting(s);
            toml::Value::try_from(CqlConfig {
                n_actions: 2,
                automatic_entropy_tuning: false,
                backup_entropy: true,
                importance_sample: false,
                clip_diff_min: (k % 2.0 == 0.0).then_some(0.5 + 0.75 * k),
                clip_diff_max: (k != 5.0).then_some(1.0 + 0.75 * k),
                ..cql_varied(s)
            })
            .unwrap()
        }),
        ("bcq", |s| {
            let k = setting(s);
            toml::Value::try_from(BcqConfig {
                actor: tiny(),
                critic: tiny(),
                vae: tiny(),
                n_actions: 3,
                discount: 0.9 + 0.01 * k,
                tau: 0.005 * k,
                lambda: 0.1 * k,
                phi: 0.05 * k,
                kl_weight: 0.2 * k,
                actor_lr: 1e-4 * k,
                critic_lr: 2e-4 * k,
                vae_lr: 1.5e-4 * k,
                seed: s,
                ..BcqConfig::default()
            })
            .unwrap()
        }),
    ]
}

/// Tiny CQL networks with the per-member scalars every branch reads scaled by the seed's
/// setting (the varied cases add the branch's own).
fn cql_varied(seed: u64) -> CqlConfig {
    let k = setting(seed);
    CqlConfig {
        actor: tiny(),
        critic: tiny(),
        discount: 0.9 + 0.01 * k,
        tau: 0.005 * k,
        actor_lr: 1e-4 * k,
        critic_lr: 2e-4 * k,
        alpha_lr: 1.5e-4 * k,
        alpha_prime_lr: 2.5e-4 * k,
        alpha_multiplier: 0.1 * k,
        temperature: 0.5 + 0.25 * k,
        cql_alpha: 1.0 + 0.5 * k,
        reward_scale: 0.5 + 0.25 * k,
        reward_bias: 0.2 * k - 0.5,
        seed,
        ..CqlConfig::default()
    }
}

/// A setting index 1..=7 derived from the seed: the varied cases' hyperparameters scale with it.
fn setting(seed: u64) -> f64 {
    (1 + seed % 7) as f64
}

/// AWR on batches without returns (an alias the helpers map to `awr`).
const ONE_STEP_AWR: &str = "awr-one-step";

fn agent_kind(case: &str) -> &str {
    if case == ONE_STEP_AWR { "awr" } else { case }
}

fn bc_table(seed: u64, loss: BcLoss) -> toml::Value {
    toml::Value::try_from(BcConfig {
        loss,
        actor: tiny(),
        seed,
        ..BcConfig::default()
    })
    .unwrap()
}

fn separate(
    kind: &str,
    table: fn(u64) -> toml::Value,
    seeds: &[u64],
    d: AgentDims,
    norm: &InputNormalizer,
) -> Vec<Box<dyn Agent>> {
    seeds
        .iter()
        .map(|&s| {
            registry::build(agent_kind(kind), table(s), d, norm.clone(), &Device::flex()).unwrap()
        })
        .collect()
}

fn stacked(
    kind: &str,
    table: fn(u64) -> toml::Value,
    seeds: &[u64],
    d: AgentDims,
    norm: &InputNormalizer,
) -> Box<dyn BatchedAgent> {
    let tables: Vec<_> = seeds.iter().map(|&s| table(s)).collect();
    batched::build(agent_kind(kind), &tables, d, norm.clone(), &Device::flex()).unwrap()
}

/// Step k's batch of member e (different data per member, as separate runs would draw),
/// with per-row returns for the `awr` case.
fn batches(case: &str, step: u64, members: usize, d: AgentDims) -> Vec<Batch> {
    (0..members)
        .map(|e| {
            let rng = &mut SmallRng::seed_from_u64(1000 * step + e as u64);
            let mut batch = random_batch(rng, d, BATCH);
            if case == "awr" {
                batch.returns = Some((0..BATCH).map(|_| rng.random_range(-2.0..3.0)).collect());
            }
            batch
        })
        .collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn probe(d: AgentDims) -> (Vec<f32>, Option<Vec<f32>>) {
    obs_and_goals(&mut SmallRng::seed_from_u64(99), d, 16)
}

#[test]
fn stacked_members_follow_separate_agents_with_the_same_seeds() {
    for (c, (kind, table)) in cases().into_iter().enumerate() {
        for d in [PLAIN, GOAL] {
            let case = format!("{kind} case {c} goal_dim {}", d.goal_dim);
            let seeds = [3u64, 5, 11];
            let norm = normalizer(&mut SmallRng::seed_from_u64(1), d);
            let mut alone = separate(kind, table, &seeds, d, &norm);
            let mut together = stacked(kind, table, &seeds, d, &norm);
            assert_eq!(together.members(), 3);
            for step in 1..=6 {
                let bs = batches(kind, step, seeds.len(), d);
                let per_member: Vec<_> = together
                    .update(&bs)
                    .unwrap()
                    .into_iter()
                    .map(|m| m.read().unwrap())
                    .collect();
                for (e, (agent, batch)) in alone.iter_mut().zip(&bs).enumerate() {
                    let want = agent.update(batch).unwrap().read().unwrap();
                    let names = |v: &subgoal::agents::MetricValues| {
                        v.0.iter().map(|(n, _)| *n).collect::<Vec<_>>()
                    };
                    assert_eq!(names(&want), names(&per_member[e]), "{case} step {step}");
                    for ((name, w), (_, g)) in want.0.iter().zip(&per_member[e].0) {
                        assert!(
                            (w - g).abs() <= 1e-4 * (1.0 + w.abs()),
                            "{case} step {step} member {e} {name}: separate {w}, batched {g}"
                        );
                    }
                }
            }
            let (obs, goals) = probe(d);
            for (e, agent) in alone.iter().enumerate() {
                let member = together.member(e).unwrap();
                assert_eq!(member.steps(), 6);
                let want = agent.act(&obs, goals.as_deref(), true).unwrap();
                let got = member.act(&obs, goals.as_deref(), true).unwrap();
                let diff = max_abs_diff(&want, &got);
                assert!(diff < 1e-4, "{case} member {e}: actions differ by {diff}");
                for ((name, w), (_, g)) in agent.param_norms().iter().zip(member.param_norms()) {
                    assert!(
                        (w - g).abs() <= 1e-4 * w.abs(),
                        "{case} member {e} ‖{name}‖: separate {w}, batched {g}"
                    );
                }
                // Acting noise is the member's own stream: that of the separate agent (which
                // has not acted either), as its checkpoint saved it.
                let dir = scratch(&format!("noise-{kind}-{}-{e}", d.goal_dim));
                agent.save(&dir).unwrap();
                let loaded = registry::load_checkpoint(&dir, &Device::flex()).unwrap();
                let want = loaded.act(&obs, goals.as_deref(), false).unwrap();
                let got = member.act(&obs, goals.as_deref(), false).unwrap();
                let _ = std::fs::remove_dir_all(&dir);
                assert!(
                    max_abs_diff(&want, &got) < 1e-3,
                    "{case} member {e}: noisy actions differ"
                );
            }
            // Members really are different agents.
            let a0 = together
                .member(0)
                .unwrap()
                .act(&obs, goals.as_deref(), true)
                .unwrap();
            let a1 = together
                .member(1)
                .unwrap()
                .act(&obs, goals.as_deref(), true)
                .unwrap();
            assert!(max_abs_diff(&a0, &a1) > 1e-3, "{case}");
        }
    }
}

/// Split into members through checkpoints, restack, continue: identical to never splitting
/// (weights and Adam moments survive the round trip).
#[test]
fn members_round_trip_through_checkpoints_and_continue_exactly() {
    for (kind, table) in cases() {
        let d = GOAL;
        let seeds = [0u64, 1];
        let norm = normalizer(&mut SmallRng::seed_from_u64(2), d);
        let mut whole = stacked(kind, table, &seeds, d, &norm);
        let mut split = stacked(kind, table, &seeds, d, &norm);
        for step in 1..=3 {
            whole.update(&batches(kind, step, 2, d)).unwrap();
            split.update(&batches(kind, step, 2, d)).unwrap();
        }
        let root = scratch(&format!("round-trip-{kind}"));
        let dirs: Vec<_> = (0..2).map(|e| root.join(format!("member-{e}"))).collect();
        for (e, dir) in dirs.iter().enumerate() {
            split.member(e).unwrap().save(dir).unwrap();
        }
        let mut resumed = batched::load(agent_kind(kind), &dirs, &Device::flex()).unwrap();
        assert_eq!(resumed.steps(), 3);
        for step in 4..=5 {
            whole.update(&batches(kind, step, 2, d)).unwrap();
            resumed.update(&batches(kind, step, 2, d)).unwrap();
        }
        let (obs, goals) = probe(d);
        for e in 0..2 {
            let (w, r) = (whole.member(e).unwrap(), resumed.member(e).unwrap());
            assert_eq!(
                w.act(&obs, goals.as_deref(), true).unwrap(),
                r.act(&obs, goals.as_deref(), true).unwrap(),
                "{kind} member {e}: a resumed batched run must continue bit-identically"
            );
            assert_eq!(w.param_norms(), r.param_norms(), "{kind}");
        }
        let _ = std::fs::remove_dir_all(root);
    }
}

/// TD3 members acting as one model (online members in lockstep): each member's rows are its
/// separate agent's actions, deterministic and exploring, the exploring noise drawn from the
/// member's own stream, which the member takes out with it; the other agent kinds say they do
/// not act batched.
#[test]
fn td3_members_act_as_one_model_each_with_its_own_exploration_stream() {
    use subgoal::agents::td3::{Td3, Td3Config};
    let d = PLAIN;
    let norm = normalizer(&mut SmallRng::seed_from_u64(4), d);
    let config = |seed| Td3Config {
        actor: tiny(),
        critic: tiny(),
        seed,
        ..Td3Config::default()
    };
    let seeds = [3u64, 5, 11];
    let agent = |s| Td3::new(config(s), d, norm.clone(), &Device::flex()).unwrap();
    let alone: Vec<Td3> = seeds.iter().map(|&s| agent(s)).collect();
    let mut together = Td3::stack(seeds.iter().map(|&s| agent(s)).collect()).unwrap();
    let mut alone: Vec<Box<dyn Agent>> = alone.into_iter().map(|a| Box::new(a) as _).collect();
    for step in 1..=3 {
        let bs = batches("td3", step, seeds.len(), d);
        together.update(&bs).unwrap();
        for (a, b) in alone.iter_mut().zip(&bs) {
            a.update(b).unwrap();
        }
    }
    let rows = 4;
    let obs_of = |e: usize| obs_and_goals(&mut SmallRng::seed_from_u64(50 + e as u64), d, rows).0;
    let obs: Vec<f32> = (0..seeds.len()).flat_map(obs_of).collect();
    let per = rows * d.act_dim;
    for deterministic in [true, false, false] {
        let got = together.act(&obs, None, deterministic).unwrap();
        assert_eq!(got.len(), seeds.len() * per);
        for (e, a) in alone.iter().enumerate() {
            let want = a.act(&obs_of(e), None, deterministic).unwrap();
            let diff = max_abs_diff(&want, &got[e * per..(e + 1) * per]);
            assert!(
                diff < 1e-5,
                "member {e} deterministic {deterministic}: actions differ by {diff}"
            );
        }
    }
    // Exploration moved each member's stream on: a member taken out now goes on drawing where
    // its separate agent does.
    for (e, a) in alone.iter().enumerate() {
        let member = together.member(e).unwrap();
        let (want, got) = (
            a.act(&obs_of(e), None, false).unwrap(),
            member.act(&obs_of(e), None, false).unwrap(),
        );
        assert!(max_abs_diff(&want, &got) < 1e-5, "member {e}: the stream");
    }
    // A number of rows that does not split over the members, and a kind that does not act.
    let err = together
        .act(&obs[..d.obs_dim * 2], None, false)
        .unwrap_err();
    assert!(err.to_string().contains("multiple of members"), "{err}");
    let bc = stacked("bc", |s| bc_table(s, BcLoss::Mse), &seeds, d, &norm);
    let err = bc.act(&obs, None, true).unwrap_err().to_string();
    assert!(err.contains("TD3 family"), "{err}");
}

/// Goal-conditioned TD3 members (HIRO's low level) bootstrap from their batches' goals of s'
/// as their separate agents do, and act on different numbers of rows each (HIRO's high
/// level: only the copies due for a goal), none for one of them.
#[test]
fn td3_members_take_next_goals_and_act_on_rows_of_their_own() {
    use subgoal::agents::td3::{Td3, Td3Config};
    let d = GOAL;
    let norm = normalizer(&mut SmallRng::seed_from_u64(6), d);
    let config = |seed| Td3Config {
        actor: tiny(),
        critic: tiny(),
        seed,
        ..Td3Config::default()
    };
    let seeds = [2u64, 7, 9];
    let agent = |s| Td3::new(config(s), d, norm.clone(), &Device::flex()).unwrap();
    let with_next_goals = |step: u64| -> Vec<Batch> {
        let mut bs = batches("td3", step, seeds.len(), d);
        for (e, b) in bs.iter_mut().enumerate() {
            let rng = &mut SmallRng::seed_from_u64(77 * step + e as u64);
            b.next_goals = Some(
                (0..BATCH * d.goal_dim)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect(),
            );
        }
        bs
    };
    let mut together = Td3::stack(seeds.iter().map(|&s| agent(s)).collect()).unwrap();
    let mut alone: Vec<Box<dyn Agent>> = seeds.iter().map(|&s| Box::new(agent(s)) as _).collect();
    let mut ignoring: Vec<Box<dyn Agent>> =
        seeds.iter().map(|&s| Box::new(agent(s)) as _).collect();
    for step in 1..=4 {
        let bs = with_next_goals(step);
        together.update(&bs).unwrap();
        for ((a, i), b) in alone.iter_mut().zip(&mut ignoring).zip(&bs) {
            a.update(b).unwrap();
            i.update(&Batch {
                next_goals: None,
                ..b.clone()
            })
            .unwrap();
        }
    }
    let rows = [2usize, 0, 3];
    let inputs = |e: usize| {
        let (o, g) = obs_and_goals(
            &mut SmallRng::seed_from_u64(60 + e as u64),
            d,
            rows[e].max(1),
        );
        let g = g.expect("goal-conditioned");
        (
            o[..rows[e] * d.obs_dim].to_vec(),
            g[..rows[e] * d.goal_dim].to_vec(),
        )
    };
    let (obs, goals): (Vec<f32>, Vec<f32>) =
        (0..seeds.len())
            .map(inputs)
            .fold((Vec::new(), Vec::new()), |(mut o, mut g), (a, b)| {
                o.extend(a);
                g.extend(b);
                (o, g)
            });
    let a = d.act_dim;
    let start = |e: usize| rows[..e].iter().sum::<usize>() * a;
    for deterministic in [true, false, false] {
        let got = together
            .act_rows(&rows, &obs, Some(&goals), deterministic)
            .unwrap();
        assert_eq!(got.len(), rows.iter().sum::<usize>() * a);
        for (e, member) in alone.iter().enumerate() {
            let (o, g) = inputs(e);
            let want = member.act(&o, Some(&g), deterministic).unwrap();
            let diff = max_abs_diff(&want, &got[start(e)..start(e) + rows[e] * a]);
            assert!(
                diff < 1e-5,
                "member {e} deterministic {deterministic}: {diff}"
            );
        }
    }
    // The goals of s' made a difference: agents that ignored them act otherwise.
    let (o, g) = inputs(0);
    let diff = max_abs_diff(
        &alone[0].act(&o, Some(&g), true).unwrap(),
        &ignoring[0].act(&o, Some(&g), true).unwrap(),
    );
    assert!(diff > 1e-6, "next goals changed nothing ({diff})");
    // Each member's stream went on by its own rows only (none for member 1).
    for (e, member) in alone.iter().enumerate() {
        let (o, g) = inputs(0);
        let out = together.member(e).unwrap();
        let diff = max_abs_diff(
            &member.act(&o, Some(&g), false).unwrap(),
            &out.act(&o, Some(&g), false).unwrap(),
        );
        assert!(diff < 1e-5, "member {e}: the stream ({diff})");
    }
    // Row counts that do not add up, and goals of s' for an agent that does not take them.
    let err = together
        .act_rows(&[1, 1, 1], &obs, Some(&goals), true)
        .unwrap_err();
    assert!(err.to_string().contains("rows of"), "{err}");
    let table = |s| toml::Value::try_from(iql_config(s, false)).unwrap();
    let mut iql = stacked("iql", table, &seeds, d, &norm);
    let err = iql.update(&with_next_goals(1)).unwrap_err().to_string();
    assert!(err.contains("next_goals") && err.contains("td3"), "{err}");
}

#[test]
fn bad_members_and_batches_are_errors() {
    let d = PLAIN;
    let norm = normalizer(&mut SmallRng::seed_from_u64(3), d);
    let build =
        |tables: &[toml::Value]| batched::build("iql", tables, d, norm.clone(), &Device::flex());
    // Configs that differ in a key that shapes the networks or the schedule: the error
    // names it and the keys that may differ.
    for (different, key) in [
        (iql_config(1, true), "deterministic_actor"),
        (
            IqlConfig {
                exp_adv_max: 50.0,
                ..iql_config(1, false)
            },
            "exp_adv_max",
        ),
        (
            IqlConfig {
                critic: subgoal::nn::mlp::MlpConfig {
                    hidden: vec![8],
                    ..tiny()
                },
                ..iql_config(1, false)
            },
            "critic",
        ),
    ] {
        let mixed = [
            toml::Value::try_from(iql_config(0, false)).unwrap(),
            toml::Value::try_from(different).unwrap(),
        ];
        let err = build(&mixed).err().expect("mixed configs").to_string();
        assert!(
            err.contains(&format!("differ in `{key}`")) && err.contains("`expectile`"),
            "{key}: {err}"
        );
    }
    assert!(build(&[]).is_err());

    // A batch count that is not the member count, for every kind.
    for (kind, table) in cases() {
        let mut two = stacked(kind, table, &[0, 1], d, &norm);
        let err = two.update(&batches(kind, 1, 3, d)).unwrap_err();
        assert!(
            err.to_string().contains("one batch per member"),
            "{kind}: {err}"
        );
    }
    let (kind, table) = cases()[0];
    let mut together = stacked(kind, table, &[0, 1], d, &norm);
    let mut wrong = batches(kind, 1, 2, d);
    wrong[1] = random_batch(&mut SmallRng::seed_from_u64(7), d, BATCH / 2);
    let err = together.update(&wrong).unwrap_err();
    assert!(err.to_string().contains("same size"), "{err}");
    let err = together.update(&batches(kind, 1, 2, GOAL)).unwrap_err();
    assert!(err.to_string().contains("goal_dim"), "{err}");
    assert!(together.member(2).is_err());

    // Returns in some members' batches only.
    let mut awr = stacked("awr", cases()[5].1, &[0, 1], d, &norm);
    let mut mixed = batches("awr", 1, 2, d);
    mixed[1].returns = None;
    let err = awr.update(&mixed).unwrap_err();
    assert!(
        err.to_string().contains("every member's batch or in none"),
        "{err}"
    );

    let table = toml::Value::Table(Default::default());
    let err = batched::build("td3", &[table], d, norm, &Device::flex())
        .err()
        .unwrap();
    assert!(
        err.to_string().contains("`td3`") && err.to_string().contains("iql"),
        "{err}"
    );
}
