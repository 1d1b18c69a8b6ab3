//! CQL, BCQ and AWR beyond the shared conformance harness (which runs them in
//! agents_conformance.rs): their config checks, the registry round trip, AWR's return
//! recursions, one "it learns" test each on the contextual bandit of `agents_learn.rs`, and
//! their loss functions against hand-computed numbers. Tiny networks (32×32), batch 64, flex.

use burn::tensor::{Device, Tensor, TensorData};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use subgoal::agents::awr::{self, Awr, AwrConfig};
use subgoal::agents::bcq::{self, Bcq, BcqConfig};
use subgoal::agents::cql::{self, Cql, CqlConfig};
use subgoal::agents::{Agent, AgentDims, Batch};
use subgoal::nn::normalizer::InputNormalizer;
use subgoal::nn::vae;

#[path = "common/agent_fixtures.rs"]
mod fixtures;
use fixtures::*;

#[test]
fn bad_configs_and_returns_are_errors() {
    // The generic bad-input checks run for every agent in agents_conformance.rs.
    let mut rng = SmallRng::seed_from_u64(8);
    let mut awr = Awr::new(
        awr_config(0),
        PLAIN,
        InputNormalizer::identity(5, 0),
        &Device::flex(),
    )
    .unwrap();
    let e = awr
        .update_with_returns(&random_batch(&mut rng, PLAIN, 8), &[0.0; 7])
        .unwrap_err()
        .to_string();
    assert!(e.contains("`returns`"), "{e}");

    assert!(
        toml::from_str::<CqlConfig>("cql_alpah = 5.0")
            .unwrap_err()
            .to_string()
            .contains("cql_alpah")
    );
    assert!(toml::from_str::<BcqConfig>("lamda = 0.75").is_err());
    assert!(toml::from_str::<AwrConfig>("bootstrap = 0.5").is_err());
    let c: AwrConfig = toml::from_str("bootstrap_w = 0.5").unwrap();
    assert_eq!(
        (c.bootstrap_weight(), c.beta, c.weight_clip),
        (0.5, 1.0, 20.0)
    );
    let c: AwrConfig = toml::from_str("td_lambda = 1.0").unwrap();
    assert_eq!(c.bootstrap_weight(), 0.0);
    // Peng et al.'s λ 0.95 by default, refreshed every few hundred updates.
    let c = AwrConfig::default();
    assert!((c.bootstrap_weight() - 0.05).abs() < 1e-12);
    assert_eq!(c.returns_refresh_every, 500);
    // The two notations of one recursion cannot both be given.
    let c: AwrConfig = toml::from_str("td_lambda = 0.9\nbootstrap_w = 0.1").unwrap();
    match c.check() {
        Err(subgoal::Error::AgentConfig { agent, key, .. }) => {
            assert_eq!((agent, key), ("awr", "bootstrap_w"))
        }
        other => panic!("{other:?}"),
    }
    let norm = InputNormalizer::identity(5, 0);
    let f = Device::flex();
    let e = Cql::new(
        CqlConfig {
            n_actions: 0,
            ..CqlConfig::default()
        },
        PLAIN,
        norm.clone(),
        &f,
    );
    assert!(e.err().unwrap().to_string().contains("n_actions"));
    let e = Cql::new(
        CqlConfig {
            max_target_backup: true,
            backup_entropy: true,
            ..CqlConfig::default()
        },
        PLAIN,
        norm.clone(),
        &f,
    );
    assert!(e.err().unwrap().to_string().contains("backup_entropy"));
    let e = Bcq::new(
        BcqConfig {
            lambda: 1.5,
            ..BcqConfig::default()
        },
        PLAIN,
        norm.clone(),
        &f,
    );
    assert!(e.err().unwrap().to_string().contains("lambda"));
    let e = Awr::new(
        AwrConfig {
            bootstrap_w: Some(2.0),
            ..AwrConfig::default()
        },
        PLAIN,
        norm,
        &f,
    );
    assert!(e.err().unwrap().to_string().contains("bootstrap_w"));
    // Paper defaults.
    let (b, c) = (BcqConfig::default(), CqlConfig::default());
    assert_eq!(
        (b.phi, b.n_actions, b.lambda, b.tau),
        (0.05, 10, 0.75, 0.005)
    );
    assert_eq!(
        (c.n_actions, c.cql_alpha, c.temperature, c.importance_sample),
        (10, 10.0, 1.0, true)
    );
}

#[test]
fn the_registry_builds_and_reloads_every_agent_here() {
    use subgoal::agents::registry;
    let mut rng = SmallRng::seed_from_u64(2);
    let table: toml::Value = toml::from_str("seed = 1\n[actor]\nhidden = [32, 32]\n").unwrap();
    for kind in ["cql", "bcq", "awr"] {
        let mut agent = registry::build(
            kind,
            table.clone(),
            GOAL,
            normalizer(&mut rng, GOAL),
            &Device::flex(),
        )
        .unwrap();
        assert_eq!(agent.name(), kind);
        agent.update(&random_batch(&mut rng, GOAL, 16)).unwrap();
        let dir = scratch(&format!("registry-{kind}"));
        agent.save(&dir).unwrap();
        let back = registry::load_checkpoint(&dir, &Device::flex()).unwrap();
        let (obs, goals) = obs_and_goals(&mut rng, GOAL, 3);
        assert_eq!(
            agent.act(&obs, goals.as_deref(), true).unwrap(),
            back.act(&obs, goals.as_deref(), true).unwrap()
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn td_lambda_returns_of_a_three_step_episode_match_the_hand_worked_recursion() {
    // r = 1, 2, 3; V(s_1), V(s_2), V(s_3) = 10, 20, 30; γ 0.9.
    let (r, v, gamma) = ([1.0f32, 2.0, 3.0], [10.0f32, 20.0, 30.0], 0.9);
    let ends = [false, false, true];
    let returns = |lambda: f64, terminal: bool| {
        let c = AwrConfig {
            td_lambda: Some(lambda),
            ..AwrConfig::default()
        };
        c.check().unwrap();
        let terminals = [false, false, terminal];
        awr::bootstrapped_returns(&r, &ends, &terminals, &v, gamma, c.bootstrap_weight()).unwrap()
    };
    let close = |got: Vec<f32>, want: [f32; 3]| {
        for (a, b) in got.iter().zip(want) {
            assert!((a - b).abs() < 1e-4, "{got:?} vs {want:?}");
        }
    };
    // λ ½, a time-limit end: R_2 = 3 + 0.9·30 = 30; R_1 = 2 + 0.9·(½·20 + ½·30) = 24.5;
    // R_0 = 1 + 0.9·(½·10 + ½·24.5) = 16.525.
    close(returns(0.5, false), [16.525, 24.5, 30.0]);
    // A terminal end does not bootstrap: R_2 = 3, R_1 = 2 + 0.9·(10 + 1.5) = 12.35,
    // R_0 = 1 + 0.9·(5 + 6.175) = 11.0575.
    close(returns(0.5, true), [11.0575, 12.35, 3.0]);
    // λ 1 is Monte Carlo (and agrees with `discounted_returns`); λ 0 the one-step target.
    close(returns(1.0, true), [5.23, 4.7, 3.0]);
    let mc = awr::discounted_returns(&r, &ends, gamma).unwrap();
    close(mc, [5.23, 4.7, 3.0]);
    close(returns(0.0, false), [10.0, 20.0, 30.0]);
}

#[test]
fn awr_trains_on_bootstrapped_returns_refreshed_from_its_value() {
    // What a training loop does per dataset: V(s_{t+1}) for every row, then the returns.
    let mut rng = SmallRng::seed_from_u64(6);
    let mut agent = Awr::new(
        awr_config(6),
        PLAIN,
        normalizer(&mut rng, PLAIN),
        &Device::flex(),
    )
    .unwrap();
    let data = random_batch(&mut rng, PLAIN, BATCH);
    let ends: Vec<bool> = (0..BATCH).map(|t| t % 16 == 15).collect();
    let terminals: Vec<bool> = (0..BATCH).map(|t| t == 31).collect();
    for _ in 0..3 {
        let next_v = agent.values(&data.next_obs, None).unwrap();
        assert_eq!(next_v.len(), BATCH);
        let w = agent.config().bootstrap_weight();
        let returns =
            awr::bootstrapped_returns(&data.rewards, &ends, &terminals, &next_v, 0.99, w).unwrap();
        let m = agent
            .update_with_returns(&data, &returns)
            .unwrap()
            .read()
            .unwrap();
        let mean = returns.iter().sum::<f32>() / BATCH as f32;
        assert!((m.get("return_mean").unwrap() - mean).abs() < 1e-4, "{m:?}");
    }
    assert_eq!(agent.steps(), 3);
}

/// 4 episodes of 16 rows on PLAIN dims (obs 5, act 3): episodes 0 and 2 end in a terminal,
/// 1 and 3 in a time limit; the file has next_observations.
fn four_episode_dataset(rng: &mut SmallRng) -> subgoal::data::Dataset {
    use subgoal::data::{Dataset, DatasetParts, Rows};
    let n = 4 * 16;
    let terminals: Vec<bool> = (0..n).map(|t| t % 16 == 15 && (t / 16) % 2 == 0).collect();
    let timeouts: Vec<bool> = (0..n).map(|t| t % 16 == 15 && (t / 16) % 2 == 1).collect();
    Dataset::new(DatasetParts {
        origin: "<memory>".into(),
        observations: Rows::new(uniform(rng, n * 5, -2.0, 3.0), 5),
        actions: Rows::new(uniform(rng, n * 3, -1.0, 1.0), 3),
        rewards: uniform(rng, n, -1.0, 1.0),
        terminals,
        timeouts,
        next_observations: Some(Rows::new(uniform(rng, n * 5, -2.0, 3.0), 5)),
        infos: Default::default(),
        source: None,
    })
    .unwrap()
}

#[test]
fn awr_returns_come_from_v_at_the_last_refresh_step_across_a_checkpoint() {
    // What makes a run resumed between two refreshes exact: the returns it recomputes are
    // those of V at the last refresh, not of the V it resumed with.
    use subgoal::agents::registry;
    let mut rng = SmallRng::seed_from_u64(17);
    let ds = four_episode_dataset(&mut rng);
    let config = AwrConfig {
        returns_refresh_every: 4,
        ..awr_config(17)
    };
    let mut agent = Awr::new(config, PLAIN, normalizer(&mut rng, PLAIN), &Device::flex()).unwrap();
    let batch = random_batch(&mut rng, PLAIN, BATCH);
    let returns = |a: &dyn Agent| a.dataset_returns(&ds).unwrap().unwrap().per_row;
    for _ in 0..4 {
        agent.update(&batch).unwrap();
    }
    let at_refresh = returns(&agent);
    for _ in 0..2 {
        agent.update(&batch).unwrap();
    }
    assert_eq!(
        returns(&agent),
        at_refresh,
        "V moved, the refresh's returns did not"
    );
    let dir = scratch("awr-target-value");
    agent.save(&dir).unwrap();
    let back = registry::load_checkpoint(&dir, &Device::flex()).unwrap();
    assert_eq!(returns(back.as_ref()), at_refresh);
    // A checkpoint from before the snapshot existed takes the saved V as it.
    std::fs::remove_file(dir.join("target_value.bpk")).unwrap();
    let legacy = registry::load_checkpoint(&dir, &Device::flex()).unwrap();
    assert_ne!(returns(legacy.as_ref()), at_refresh);
    for _ in 0..2 {
        agent.update(&batch).unwrap();
    }
    assert_ne!(returns(&agent), at_refresh, "refreshed at step 8");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn awr_value_loss_falls_and_refreshed_returns_follow_the_current_value() {
    // The training loop's cycle: returns over the dataset from the current V
    // (`dataset_returns`), a block of updates regressing on them, refresh, repeat.
    let mut rng = SmallRng::seed_from_u64(16);
    let ds = four_episode_dataset(&mut rng);
    let n = ds.len();
    let config = AwrConfig {
        bootstrap_w: Some(0.5),
        returns_refresh_every: 100,
        ..awr_config(16)
    };
    let mut agent = Awr::new(config, PLAIN, normalizer(&mut rng, PLAIN), &Device::flex()).unwrap();
    // V(s_{t+1}) per row, assembled here: the next row inside an episode, the file's
    // next_observations at an episode end.
    let (obs, file_next) = (
        ds.observations().as_slice(),
        ds.next_observations().unwrap().as_slice(),
    );
    let ends: Vec<bool> = (0..n).map(|t| t % 16 == 15).collect();
    let mut next_obs = Vec::with_capacity(n * 5);
    for (t, &end) in ends.iter().enumerate() {
        let (src, row) = if end { (file_next, t) } else { (obs, t + 1) };
        next_obs.extend_from_slice(&src[row * 5..(row + 1) * 5]);
    }
    let batch = Batch {
        obs: obs.to_vec(),
        actions: ds.actions().as_slice().to_vec(),
        rewards: ds.rewards().to_vec(),
        next_obs: next_obs.clone(),
        masks: ds
            .terminals()
            .iter()
            .map(|&t| if t { 0.0 } else { 1.0 })
            .collect(),
        goals: None,
        next_goals: None,
        batch_size: n,
        obs_dim: 5,
        act_dim: 3,
        goal_dim: 0,
        returns: None,
    };
    let mut refreshes: Vec<Vec<f32>> = Vec::new();
    let mut losses = Vec::new();
    for _ in 0..4 {
        let r = agent.dataset_returns(&ds).unwrap().unwrap();
        assert_eq!(r.refresh_every, Some(agent.config().returns_refresh_every));
        // The refresh is the recursion over the *current* V.
        let v = agent.values(&next_obs, None).unwrap();
        let want =
            awr::bootstrapped_returns(ds.rewards(), &ends, ds.terminals(), &v, 0.99, 0.5).unwrap();
        for (t, (a, b)) in r.per_row.iter().zip(&want).enumerate() {
            assert!(
                (a - b).abs() < 1e-5,
                "row {t}: refreshed {a} vs recursion {b}"
            );
        }
        for _ in 0..100 {
            let m = agent
                .update_with_returns(&batch, &r.per_row)
                .unwrap()
                .read()
                .unwrap();
            losses.push(m.get("value_loss").unwrap());
        }
        refreshes.push(r.per_row);
    }
    assert_eq!(agent.steps(), 400);
    for k in 1..refreshes.len() {
        let (prev, cur) = (&refreshes[k - 1], &refreshes[k]);
        let moved = prev
            .iter()
            .zip(cur)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            moved > 0.05,
            "refresh {k} left the returns where they were (max change {moved})"
        );
        // A terminal end never bootstraps: R_T = r_T on every refresh.
        for (t, (&terminal, (&got, &r))) in ds
            .terminals()
            .iter()
            .zip(cur.iter().zip(ds.rewards()))
            .enumerate()
        {
            if terminal {
                assert_eq!(got, r, "terminal row {t}");
            }
        }
        // Rows that bootstrap (all but the terminal ends) moved with V.
        let moved_rows = (0..n)
            .filter(|&t| !ds.terminals()[t] && (prev[t] - cur[t]).abs() > 1e-4)
            .count();
        assert!(
            moved_rows > n / 2,
            "refresh {k}: only {moved_rows} rows moved"
        );
    }
    let first: f32 = losses[..5].iter().sum::<f32>() / 5.0;
    let last: f32 = losses[losses.len() - 5..].iter().sum::<f32>() / 5.0;
    println!("value loss {first:.4} → {last:.4}");
    assert!(
        last < 0.3 * first,
        "value loss did not fall: first {first}, last {last}"
    );
}

// ---------------------------------------------------------------- CQL's CORL networks

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

/// Max |G − gain²·I| over the Gram matrix of the smaller side of a row-major `[rows, cols]`.
fn orthogonality_error(w: &[f32], rows: usize, cols: usize, gain: f64) -> f64 {
    let at = |r: usize, c: usize| w[r * cols + c] as f64;
    let n = rows.min(cols);
    let mut worst: f64 = 0.0;
    for i in 0..n {
        for j in 0..n {
            let g: f64 = if rows <= cols {
                (0..cols).map(|k| at(i, k) * at(j, k)).sum()
            } else {
                (0..rows).map(|k| at(k, i) * at(k, j)).sum()
            };
            let want = if i == j { gain * gain } else { 0.0 };
            worst = worst.max((g - want).abs());
        }
    }
    worst
}

/// (m, o) of a CQL actor's log-std affine.
fn affine(agent: &Cql) -> (f32, f32) {
    let a = agent.actor().log_std_affine.as_ref().expect("an affine");
    (host(a.multiplier())[0], host(a.offset())[0])
}

/// A fresh CQL agent starts where CORL's does: an actor with μ ≈ 0 and log σ ≈ −1 (its last
/// layer is Xavier-uniform with gain 1e-2, the affine starts at m = 1, o = −1) and critics
/// with orthogonal weights (gain √2, the last layer 1e-2) and zero biases.
#[test]
fn a_fresh_cql_agent_starts_from_corls_networks() {
    let c: CqlConfig = toml::from_str("").unwrap();
    assert!(c.orthogonal_init && c.log_std_affine);
    assert_eq!((c.log_std_multiplier, c.log_std_offset), (1.0, -1.0));
    let f = Device::flex();
    let mut rng = SmallRng::seed_from_u64(12);
    let agent = Cql::new(cql_config(12), PLAIN, InputNormalizer::identity(5, 0), &f).unwrap();
    assert_eq!(affine(&agent), (1.0, -1.0));
    let rows = 64;
    let obs = Tensor::<2>::from_data(
        TensorData::new(uniform(&mut rng, rows * 5, -2.0, 3.0), [rows, 5]),
        &f,
    );
    let p = burn::module::Module::valid(agent.actor()).params(obs, None);
    let (mean, log_std) = (host(p.mean), host(p.log_std));
    assert!(mean.iter().all(|m| m.abs() < 0.05), "{mean:?}");
    assert!(
        log_std.iter().all(|l| (l + 1.0).abs() < 0.05),
        "{log_std:?}"
    );
    // The actor's last layer: Xavier-uniform, gain 1e-2, zero bias; its hidden layers keep
    // PyTorch's default (nonzero biases).
    let layers = &agent.actor().net.layers;
    let last = layers.last().unwrap();
    let bound = 1e-2 * (6.0f32 / (32.0 + 6.0)).sqrt();
    assert!(host(last.weight.val()).iter().all(|w| w.abs() <= bound));
    assert!(host(last.bias.val()).iter().all(|&b| b == 0.0));
    assert!(host(layers[0].bias.val()).iter().any(|&b| b != 0.0));

    // Critics: two heads; [in, out] per layer, in = obs + act.
    let widths = [8, 32, 32, 1];
    for (l, layer) in agent.critic().net.layers.iter().enumerate() {
        let gain = if l == 2 { 1e-2 } else { 2f64.sqrt() };
        let (rows, cols) = (widths[l], widths[l + 1]);
        let w = host(layer.weight.val());
        for head in 0..2 {
            let wh = &w[head * rows * cols..(head + 1) * rows * cols];
            let err = orthogonality_error(wh, rows, cols, gain);
            assert!(err < 1e-5, "critic layer {l} head {head}: {err}");
        }
        assert!(host(layer.bias.val()).iter().all(|&b| b == 0.0));
    }
    // Without orthogonal init: CORL's other branch (default hidden layers, Xavier last layer).
    let c = CqlConfig {
        orthogonal_init: false,
        ..cql_config(12)
    };
    let agent = Cql::new(c, PLAIN, InputNormalizer::identity(5, 0), &f).unwrap();
    let layers = &agent.critic().net.layers;
    assert!(host(layers[0].bias.val()).iter().any(|&b| b != 0.0));
    let bound = 1e-2 * (6.0f32 / 33.0).sqrt();
    assert!(
        host(layers[2].weight.val())
            .iter()
            .all(|w| w.abs() <= bound)
    );
    assert!(host(layers[2].bias.val()).iter().all(|&b| b == 0.0));
}

/// The affine's m and o train with the actor (its optimizer, its moments) and come back from a
/// checkpoint; a non-finite start is a config error.
#[test]
fn cql_log_std_affine_trains_and_round_trips_through_checkpoints() {
    let f = Device::flex();
    let mut rng = SmallRng::seed_from_u64(13);
    let norm = normalizer(&mut rng, PLAIN);
    let c = CqlConfig {
        actor_lr: 1e-3,
        ..cql_config(13)
    };
    let mut agent = Cql::new(c, PLAIN, norm.clone(), &f).unwrap();
    for _ in 0..5 {
        agent.update(&random_batch(&mut rng, PLAIN, BATCH)).unwrap();
    }
    let (m, o) = affine(&agent);
    assert!(
        (m - 1.0).abs() > 1e-4 && (o + 1.0).abs() > 1e-4,
        "m {m}, o {o}"
    );
    let dir = scratch("cql-affine");
    agent.save(&dir).unwrap();
    let mut back = Cql::from_checkpoint(&dir, &f).unwrap();
    assert_eq!(affine(&back), (m, o));
    // The moments came back too: the next step is the same.
    let batch = random_batch(&mut rng, PLAIN, BATCH);
    agent.update(&batch).unwrap();
    back.update(&batch).unwrap();
    assert_eq!(affine(&back), affine(&agent));
    let (obs, _) = obs_and_goals(&mut rng, PLAIN, 4);
    assert_eq!(
        agent.act(&obs, None, false).unwrap(),
        back.act(&obs, None, false).unwrap()
    );
    std::fs::remove_dir_all(&dir).unwrap();

    for key in ["log_std_multiplier", "log_std_offset"] {
        let mut c = cql_config(0);
        match key {
            "log_std_multiplier" => c.log_std_multiplier = f64::INFINITY,
            _ => c.log_std_offset = f64::NAN,
        }
        let e = Cql::new(c, PLAIN, norm.clone(), &f)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains(key), "{e}");
    }
}

/// A checkpoint written before the log-std affine and the CORL init existed (its agent.json
/// lacks the keys, its actor.bpk has no m, o) loads with the affine off and acts and trains
/// on exactly as the agent that wrote it; an agent with the affine refuses it by name.
#[test]
fn a_cql_checkpoint_from_before_the_log_std_affine_loads_as_it_was() {
    let f = Device::flex();
    let mut rng = SmallRng::seed_from_u64(14);
    let norm = normalizer(&mut rng, PLAIN);
    let old = CqlConfig {
        log_std_affine: false,
        ..cql_config(14)
    };
    let mut agent = Cql::new(old, PLAIN, norm.clone(), &f).unwrap();
    assert!(agent.actor().log_std_affine.is_none());
    for _ in 0..3 {
        agent.update(&random_batch(&mut rng, PLAIN, BATCH)).unwrap();
    }
    let dir = scratch("cql-legacy");
    agent.save(&dir).unwrap();
    let meta = dir.join("agent.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&meta).unwrap()).unwrap();
    let config = json["config"].as_object_mut().unwrap();
    for key in [
        "orthogonal_init",
        "log_std_affine",
        "log_std_multiplier",
        "log_std_offset",
    ] {
        assert!(config.remove(key).is_some(), "{key}");
    }
    std::fs::write(&meta, serde_json::to_string_pretty(&json).unwrap()).unwrap();

    let mut back = Cql::from_checkpoint(&dir, &f).unwrap();
    assert!(!back.config().log_std_affine);
    assert!(back.actor().log_std_affine.is_none());
    let (obs, _) = obs_and_goals(&mut rng, PLAIN, 4);
    for deterministic in [true, false] {
        assert_eq!(
            agent.act(&obs, None, deterministic).unwrap(),
            back.act(&obs, None, deterministic).unwrap()
        );
    }
    let batch = random_batch(&mut rng, PLAIN, BATCH);
    agent.update(&batch).unwrap();
    back.update(&batch).unwrap();
    assert_eq!(
        agent.act(&obs, None, true).unwrap(),
        back.act(&obs, None, true).unwrap()
    );
    let any = subgoal::agents::registry::load_checkpoint(&dir, &f).unwrap();
    assert_eq!(any.name(), "cql");

    let mut fresh = Cql::new(cql_config(14), PLAIN, norm, &f).unwrap();
    let e = fresh.load(&dir).unwrap_err().to_string();
    assert!(e.contains("log_std_affine"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---------------------------------------------------------------- loss functions

fn t2(v: &[f32], r: usize, c: usize) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), [r, c]), &Device::flex())
}

fn t3(v: &[f32], s: [usize; 3]) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), &Device::flex())
}

fn t1(v: &[f32]) -> Tensor<1> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), &Device::flex())
}

fn vec2(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn close(got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
    for (g, w) in got.iter().zip(want) {
        assert!((*g as f64 - w).abs() < tol, "{got:?} vs {want:?}");
    }
}

#[test]
fn cql_logsumexp_penalty_matches_hand_numbers() {
    // One head, K = 3, B = 2: columns (0, 1, 2) and (10, 10, 10).
    let x = t3(&[0.0, 10.0, 1.0, 10.0, 2.0, 10.0], [1, 3, 2]);
    let lse = |xs: &[f64], t: f64| t * xs.iter().map(|x| (x / t).exp()).sum::<f64>().ln();
    close(
        &vec2(cql::logsumexp_dim1(x.clone(), 1.0)),
        &[lse(&[0., 1., 2.], 1.0), lse(&[10.; 3], 1.0)],
        1e-4,
    );
    close(
        &vec2(cql::logsumexp_dim1(x, 2.0)),
        &[lse(&[0., 1., 2.], 2.0), lse(&[10.; 3], 2.0)],
        1e-4,
    );

    // n = 1, B = 1, E = 2, A = 2: Q(s, a) = (1, 2); Q of random, current, next actions.
    let q_data = t2(&[1.0, 2.0], 2, 1);
    let q_rand = t3(&[0.5, 0.0], [2, 1, 1]);
    let q_cur = t3(&[1.5, 3.0], [2, 1, 1]);
    let q_next = t3(&[-1.0, 1.0], [2, 1, 1]);
    let logp_cur = t3(&[-0.5], [1, 1, 1]);
    let logp_next = t3(&[0.25], [1, 1, 1]);
    let log_u = 2.0 * 0.5f64.ln();
    let is = [
        lse(&[0.5 - log_u, -1.0 - 0.25, 1.5 + 0.5], 1.0),
        lse(&[0.0 - log_u, 1.0 - 0.25, 3.0 + 0.5], 1.0),
    ];
    let ood = cql::cql_ood(
        q_data.clone(),
        q_rand.clone(),
        q_cur.clone(),
        logp_cur.clone(),
        q_next.clone(),
        logp_next.clone(),
        2,
        1.0,
        true,
    );
    close(&vec2(ood.clone()), &is, 1e-4);
    let gap = cql::cql_gap(ood.clone(), q_data.clone(), None, None);
    close(&vec1(gap), &[is[0] - 1.0, is[1] - 2.0], 1e-4);
    let clipped = cql::cql_gap(ood, q_data.clone(), Some(0.0), Some(2.0));
    close(
        &vec1(clipped),
        &[(is[0] - 1.0).clamp(0.0, 2.0), (is[1] - 2.0).clamp(0.0, 2.0)],
        1e-4,
    );
    // Without importance sampling: raw values, the dataset Q included.
    let raw = cql::cql_ood(
        q_data.clone(),
        q_rand,
        q_cur,
        logp_cur,
        q_next,
        logp_next,
        2,
        1.0,
        false,
    );
    close(
        &vec2(raw),
        &[
            lse(&[0.5, 1.0, -1.0, 1.5], 1.0),
            lse(&[0.0, 2.0, 1.0, 3.0], 1.0),
        ],
        1e-4,
    );
}

#[test]
fn bcq_vae_loss_and_soft_clipped_target_match_hand_numbers() {
    // recon − a = (0.5, −1) → mse 0.625. μ = (1, 0), log σ = (0, ln 2): per-dim terms
    // 1 + 0 − 1 − 1 = −1 and 1 + 2 ln 2 − 0 − 4 → KL = −½·mean = (4 − 2 ln 2)/4.
    let kl = (4.0 - 2.0 * 2f64.ln()) / 4.0;
    let (recon, a) = (t2(&[0.5, 0.0], 1, 2), t2(&[0.0, 1.0], 1, 2));
    let (mean, log_std) = (t2(&[1.0, 0.0], 1, 2), t2(&[0.0, 2f32.ln()], 1, 2));
    close(
        &vec1(vae::vae_kl(mean.clone(), log_std.clone())),
        &[kl],
        1e-5,
    );
    close(
        &vec1(vae::vae_loss(recon, a, mean, log_std, 0.5)),
        &[0.625 + 0.5 * kl],
        1e-5,
    );
    // λ·min + (1 − λ)·max over two heads, λ = 0.75.
    let qs = t2(&[1.0, 4.0, 3.0, -2.0], 2, 2);
    close(
        &vec1(bcq::soft_clipped_q(qs, 0.75)),
        &[0.75 * 1.0 + 0.25 * 3.0, 0.75 * -2.0 + 0.25 * 4.0],
        1e-6,
    );
}

#[test]
fn awr_weights_and_both_return_recursions_match_hand_numbers() {
    // w = min(exp(A/β), 20), β = 0.5.
    let w = vec1(awr::awr_weights(t1(&[0.0, 1.0, -1.0, 5.0]), 0.5, 20.0));
    close(&w, &[1.0, 2f64.exp(), (-2f64).exp(), 20.0], 1e-4);
    close(
        &vec1(awr::awr_actor_loss(t1(&[1.0, 2.0]), t1(&[-1.0, -3.0]))),
        &[3.5],
        1e-6,
    );

    // Two episodes: rows 0..2 (ends at 2, time limit), rows 3..4 (terminal at 4). γ = 0.5.
    let r = [1.0, 2.0, 4.0, 1.0, 1.0];
    let ends = [false, false, true, false, true];
    let terminals = [false, false, false, false, true];
    let next_v = [10.0, 20.0, 8.0, 6.0, 100.0];
    let mc = awr::discounted_returns(&r, &ends, 0.5).unwrap();
    close(
        &mc,
        &[
            1.0 + 0.5 * (2.0 + 0.5 * 4.0),
            2.0 + 0.5 * 4.0,
            4.0,
            1.5,
            1.0,
        ],
        1e-6,
    );
    let w = 0.05;
    let r2 = 4.0 + 0.5 * 8.0; // time limit: bootstraps V(s_3)
    let r1 = 2.0 + 0.5 * ((1.0 - w) * r2 + w * 20.0);
    let r0 = 1.0 + 0.5 * ((1.0 - w) * r1 + w * 10.0);
    let r4 = 1.0; // terminal
    let r3 = 1.0 + 0.5 * ((1.0 - w) * r4 + w * 6.0);
    let boot = awr::bootstrapped_returns(&r, &ends, &terminals, &next_v, 0.5, w).unwrap();
    close(&boot, &[r0, r1, r2, r3, r4], 1e-5);
    // w = 0 with terminal ends is the Monte Carlo return.
    let all_terminal = [false, false, true, false, true];
    let zero = awr::bootstrapped_returns(&r, &ends, &all_terminal, &next_v, 0.5, 0.0).unwrap();
    close(
        &zero,
        &mc.iter().map(|&x| x as f64).collect::<Vec<_>>(),
        1e-6,
    );
    assert!(
        awr::discounted_returns(&r, &ends[..4], 0.5)
            .unwrap_err()
            .to_string()
            .contains("episode_ends")
    );
}

#[test]
fn awr_return_recursions_on_a_terminal_and_a_timeout_episode() {
    // Episode A: rows 0..3, ends in a terminal at row 2. Episode B: rows 3..6, ends in a
    // time limit at row 5. γ = 0.9, w = 0.5. next_v[t] = V(s_{t+1}); row 2's 50 must be
    // ignored (terminal), row 5's 5 must be used (time limit).
    let r = [1.0, 2.0, 3.0, -1.0, 0.0, 2.0];
    let ends = [false, false, true, false, false, true];
    let terminals = [false, false, true, false, false, false];
    let next_v = [4.0, 6.0, 50.0, 10.0, -2.0, 5.0];
    // Monte Carlo: R2 = 3, R1 = 2 + 0.9·3 = 4.7, R0 = 1 + 0.9·4.7 = 5.23;
    //              R5 = 2, R4 = 0 + 0.9·2 = 1.8, R3 = −1 + 0.9·1.8 = 0.62.
    let mc = awr::discounted_returns(&r, &ends, 0.9).unwrap();
    close(&mc, &[5.23, 4.7, 3.0, 0.62, 1.8, 2.0], 1e-5);
    // The final row always ends an episode, flagged or not.
    let mut unflagged = ends;
    unflagged[5] = false;
    close(
        &awr::discounted_returns(&r, &unflagged, 0.9).unwrap(),
        &[5.23, 4.7, 3.0, 0.62, 1.8, 2.0],
        1e-5,
    );
    // Bootstrapped, ends: R_T = r_T + γ·(1 − terminal)·V(s_{T+1}):
    //   R2 = 3 + 0 = 3 (terminal), R5 = 2 + 0.9·5 = 6.5 (time limit).
    // Inside: R_t = r_t + γ·((1 − w)·R_{t+1} + w·V(s_{t+1})):
    //   R1 = 2 + 0.9·(0.5·3 + 0.5·6) = 2 + 0.9·4.5 = 6.05
    //   R0 = 1 + 0.9·(0.5·6.05 + 0.5·4) = 1 + 0.9·5.025 = 5.5225
    //   R4 = 0 + 0.9·(0.5·6.5 + 0.5·(−2)) = 0.9·2.25 = 2.025
    //   R3 = −1 + 0.9·(0.5·2.025 + 0.5·10) = −1 + 0.9·6.0125 = 4.41125
    let boot = awr::bootstrapped_returns(&r, &ends, &terminals, &next_v, 0.9, 0.5).unwrap();
    close(&boot, &[5.5225, 6.05, 3.0, 4.41125, 2.025, 6.5], 1e-5);
    let boot = awr::bootstrapped_returns(&r, &unflagged, &terminals, &next_v, 0.9, 0.5).unwrap();
    close(&boot, &[5.5225, 6.05, 3.0, 4.41125, 2.025, 6.5], 1e-5);
    // Had episode A ended in a time limit instead: R2 = 3 + 0.9·50 = 48,
    // R1 = 2 + 0.9·(0.5·48 + 0.5·6) = 26.3, R0 = 1 + 0.9·(0.5·26.3 + 0.5·4) = 14.635.
    let no_terminal = [false; 6];
    let boot = awr::bootstrapped_returns(&r, &ends, &no_terminal, &next_v, 0.9, 0.5).unwrap();
    close(&boot, &[14.635, 26.3, 48.0, 4.41125, 2.025, 6.5], 1e-4);
}

// ---------------------------------------------------------------- TD3 target

#[test]
fn td3_targets_clamp_the_smoothed_action_take_the_twin_min_and_mask() {
    use burn::module::Param;
    use subgoal::agents::td3::td3_targets;
    use subgoal::nn::critic::QEnsemble;
    use subgoal::nn::mlp::MlpConfig;
    use subgoal::nn::policy::DeterministicPolicy;
    let d = Device::flex();
    let mut rng = SmallRng::seed_from_u64(0);
    // Linear networks (no hidden layer), 2 batched members, obs 1, act 1, B = 3.
    let linear = MlpConfig::new(&[]);
    let param = |v: Vec<f32>, shape: [usize; 3]| Param::from_data(TensorData::new(v, shape), &d);
    // π'_0(s) = tanh(s), π'_1(s) = tanh(2s).
    let mut actor = DeterministicPolicy::with_members(2, 1, 0, 1, &linear, &d, &mut rng);
    actor.net.layers[0].weight = param(vec![1.0, 2.0], [2, 1, 1]);
    actor.net.layers[0].bias = param(vec![0.0, 0.0], [2, 1, 1]);
    // Heads over [s | a]: member 0's twin Q1 = s + 2a, Q2 = −s + a + 0.5;
    // member 1's twin Q3 = s + a + 1, Q4 = 2.
    let mut critic = QEnsemble::new(4, 1, 0, 1, &linear, &d, &mut rng);
    critic.net.layers[0].weight = param(vec![1.0, 2.0, -1.0, 1.0, 1.0, 1.0, 0.0, 0.0], [4, 2, 1]);
    critic.net.layers[0].bias = param(vec![0.0, 0.5, 1.0, 2.0], [4, 1, 1]);
    let next_obs = t3(&[0.0, 2.0, -1.0, 1.0, -3.0, 0.5], [2, 3, 1]);
    let noise = t3(&[0.3, 0.5, -0.5, -0.2, -0.4, 0.1], [2, 3, 1]);
    let rewards = t2(&[1.0, -0.5, 2.0, 0.0, 1.0, -1.0], 2, 3);
    let masks = t2(&[1.0, 1.0, 0.0, 1.0, 1.0, 1.0], 2, 3);
    let y = vec2(td3_targets(
        &actor, &critic, next_obs, None, rewards, masks, noise, 0.9,
    ));
    let tanh = |x: f64| x.tanh();
    // Member 0:
    //  row 0: a = tanh 0 + 0.3 = 0.3; Q1 = 0.6, Q2 = 0.8 → min Q1; y = 1 + 0.9·0.6 = 1.54.
    //  row 1: a = tanh 2 + 0.5 = 1.464 → clamped to 1; Q1 = 4, Q2 = −0.5 → min Q2;
    //         y = −0.5 + 0.9·(−0.5) = −0.95 (unclamped it would be −0.5324).
    //  row 2: mask 0 → y = r = 2 (the masked min is Q1 = −1 − 2 = −3, which would give −0.7).
    // Member 1 (heads 2 and 3):
    //  row 0: a = tanh 2 − 0.2 = 0.764; Q3 = 2.764, Q4 = 2 → min Q4; y = 0 + 0.9·2 = 1.8.
    //  row 1: a = tanh(−6) − 0.4 = −1.39999 → clamped to −1; Q3 = −3 − 1 + 1 = −3, Q4 = 2;
    //         y = 1 + 0.9·(−3) = −1.7 (unclamped: −2.06).
    //  row 2: a = tanh 1 + 0.1 = 0.862; Q3 = 2.362, Q4 = 2; y = −1 + 0.9·2 = 0.8.
    let want = [1.54, -0.95, 2.0, 1.8, -1.7, 0.8];
    close(&y, &want, 1e-5);
    // The inputs of the clamped rows really leave [−1, 1]: the clamp is what the test sees.
    assert!(tanh(2.0) + 0.5 > 1.0 && tanh(-6.0) - 0.4 < -1.0);
    // Discount 0: y = r whatever the critic says.
    let y0 = vec2(td3_targets(
        &actor,
        &critic,
        t3(&[0.0, 2.0, -1.0, 1.0, -3.0, 0.5], [2, 3, 1]),
        None,
        t2(&[1.0, -0.5, 2.0, 0.0, 1.0, -1.0], 2, 3),
        t2(&[1.0; 6], 2, 3),
        t3(&[0.0; 6], [2, 3, 1]),
        0.0,
    ));
    close(&y0, &[1.0, -0.5, 2.0, 0.0, 1.0, -1.0], 1e-6);
}

// ---------------------------------------------------------------- it learns

const OBS: usize = 3;
const ACT: usize = 2;
const N: usize = 4096;
const EVAL: usize = 512;

struct Data {
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
}

fn target(s: &[f32]) -> [f32; ACT] {
    [0.8 * s[0], -0.8 * s[1]]
}

fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// The bandit of `agents_learn.rs`: `noise` None for uniform actions, Some(σ) for expert + N(0, σ²).
fn collect(noise: Option<f32>, rng: &mut SmallRng) -> Data {
    let obs: Vec<f32> = (0..N * OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut actions = Vec::with_capacity(N * ACT);
    let mut rewards = Vec::with_capacity(N);
    for i in 0..N {
        let best = target(&obs[i * OBS..(i + 1) * OBS]);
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
        obs,
        actions,
        rewards,
    }
}

const DIMS: AgentDims = AgentDims {
    obs_dim: OBS,
    act_dim: ACT,
    goal_dim: 0,
};

fn data_norm(d: &Data) -> InputNormalizer {
    InputNormalizer::from_dataset(&d.obs, OBS, None).unwrap()
}

fn sample(d: &Data, rng: &mut SmallRng) -> Batch {
    let mut b = Batch {
        batch_size: BATCH,
        obs_dim: OBS,
        act_dim: ACT,
        goal_dim: 0,
        ..Batch::default()
    };
    for _ in 0..BATCH {
        let i = rng.random_range(0..N);
        b.obs.extend_from_slice(&d.obs[i * OBS..(i + 1) * OBS]);
        b.actions
            .extend_from_slice(&d.actions[i * ACT..(i + 1) * ACT]);
        b.rewards.push(d.rewards[i]);
    }
    b.next_obs = b.obs.clone();
    b.masks = vec![0.0; BATCH];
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

fn assert_learns(agent: &dyn Agent, d: &Data, label: &str) {
    let mut rng = SmallRng::seed_from_u64(12345);
    let obs: Vec<f32> = (0..EVAL * OBS)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let actions = agent.act(&obs, None, true).unwrap();
    let (mut ours, mut constant) = (0.0, 0.0);
    for i in 0..EVAL {
        let best = target(&obs[i * OBS..(i + 1) * OBS]);
        ours += sq_dist(&actions[i * ACT..(i + 1) * ACT], &best);
        constant += sq_dist(&[0.0; ACT], &best);
    }
    let (ours, constant) = (ours / EVAL as f32, constant / EVAL as f32);
    let behaviour = -d.rewards.iter().sum::<f32>() / N as f32;
    println!(
        "{label}: regret {ours:.4} vs best constant action {constant:.4} and behaviour {behaviour:.4}"
    );
    assert!(
        ours < 0.25 * constant,
        "{label}: regret {ours} is not well below the best constant action's {constant}"
    );
    assert!(
        ours < 0.25 * behaviour,
        "{label}: regret {ours} is not well below the behaviour's {behaviour}"
    );
}

#[test]
fn cql_finds_the_best_actions_in_random_data() {
    let data = collect(None, &mut SmallRng::seed_from_u64(3));
    let c = CqlConfig {
        actor_lr: 1e-3,
        // α at the policy's rate, as CORL couples them.
        alpha_lr: 1e-3,
        critic_lr: 1e-3,
        cql_alpha: 1.0,
        ..cql_config(3)
    };
    let mut agent = Cql::new(c, DIMS, data_norm(&data), &Device::flex()).unwrap();
    train(&mut agent, &data, 2000, 4);
    assert_learns(&agent, &data, "cql");
}

#[test]
fn bcq_improves_on_noisy_expert_actions() {
    let data = collect(Some(0.5), &mut SmallRng::seed_from_u64(5));
    let mut agent = Bcq::new(bcq_config(5), DIMS, data_norm(&data), &Device::flex()).unwrap();
    train(&mut agent, &data, 2000, 6);
    assert_learns(&agent, &data, "bcq");
}

#[test]
fn awr_finds_the_best_actions_in_random_data() {
    let data = collect(None, &mut SmallRng::seed_from_u64(7));
    // β 0.1 with a loose clip: with the paper's clip of 20 most better-than-average actions
    // saturate the weight on this task, and the fit is the mean of a wide region.
    let c = AwrConfig {
        beta: 0.1,
        weight_clip: 1000.0,
        actor_lr: 1e-3,
        value_lr: 1e-3,
        ..awr_config(7)
    };
    let mut agent = Awr::new(c, DIMS, data_norm(&data), &Device::flex()).unwrap();
    // One-step episodes: R = r, through the explicit-returns path.
    let mut rng = SmallRng::seed_from_u64(8);
    for _ in 0..2000 {
        let b = sample(&data, &mut rng);
        let returns = b.rewards.clone();
        agent.update_with_returns(&b, &returns).unwrap();
    }
    assert_learns(&agent, &data, "awr");
}

// ---------------------------------------------------------------- AWR on a dataset

fn two_episode_dataset() -> subgoal::data::Dataset {
    use subgoal::data::{Dataset, DatasetParts, Rows};
    // Rows 0..3 end in a terminal, rows 3..6 in a time limit; rewards 1..6.
    let n = 6;
    let mut terminals = vec![false; n];
    let mut timeouts = vec![false; n];
    terminals[2] = true;
    timeouts[5] = true;
    Dataset::new(DatasetParts {
        origin: "<memory>".into(),
        observations: Rows::new((0..n * 5).map(|i| (i as f32 * 0.37).sin()).collect(), 5),
        actions: Rows::new(
            (0..n * 3).map(|i| (i as f32 * 0.11).cos() * 0.5).collect(),
            3,
        ),
        rewards: (1..=n).map(|r| r as f32).collect(),
        terminals,
        timeouts,
        next_observations: Some(Rows::new((0..n * 5).map(|i| i as f32 * 0.01).collect(), 5)),
        infos: Default::default(),
        source: None,
    })
    .unwrap()
}

#[test]
fn awr_regresses_on_whole_episode_returns_of_the_dataset() {
    let ds = two_episode_dataset();
    let norm = InputNormalizer::identity(5, 0);
    let make = |w: f64| {
        let config = AwrConfig {
            bootstrap_w: Some(w),
            ..awr_config(3)
        };
        Awr::new(config, PLAIN, norm.clone(), &Device::flex()).unwrap()
    };
    // Plain AWR: Monte Carlo returns that restart at each episode, never refreshed.
    let plain = make(0.0);
    let r = plain.dataset_returns(&ds).unwrap().unwrap();
    let g = 0.99f32;
    let hand = [
        1.0 + g * (2.0 + g * 3.0),
        2.0 + g * 3.0,
        3.0,
        4.0 + g * (5.0 + g * 6.0),
        5.0 + g * 6.0,
        6.0,
    ];
    for (a, b) in r.per_row.iter().zip(hand) {
        assert!((a - b).abs() < 1e-4, "{:?} vs {hand:?}", r.per_row);
    }
    assert_eq!(r.refresh_every, None);

    // bootstrap-AWR: V(s_{t+1}) from the next row inside an episode and from the file's
    // next_observations at an episode end; refreshed with the current V.
    let boot = make(0.5);
    let r = boot.dataset_returns(&ds).unwrap().unwrap();
    assert_eq!(r.refresh_every, Some(500));
    let obs = ds.observations().as_slice();
    let next_rows = ds.next_observations().unwrap().as_slice();
    let mut next = Vec::new();
    for t in 0..6 {
        let src = if t == 2 || t == 5 {
            &next_rows[t * 5..(t + 1) * 5]
        } else {
            &obs[(t + 1) * 5..(t + 2) * 5]
        };
        next.extend_from_slice(src);
    }
    let v = boot.values(&next, None).unwrap();
    let ends = [false, false, true, false, false, true];
    let terms = [false, false, true, false, false, false];
    let want = awr::bootstrapped_returns(ds.rewards(), &ends, &terms, &v, 0.99, 0.5).unwrap();
    assert_eq!(r.per_row, want);
    // The timeout row bootstraps (6 + γ·V), the terminal one does not.
    assert_eq!(r.per_row[2], 3.0);
    assert!((r.per_row[5] - (6.0 + 0.99 * v[5])).abs() < 1e-5);

    // Goal-conditioned AWR keeps one-step targets (relabeled goals change the rewards).
    let gc = Awr::new(
        awr_config(3),
        GOAL,
        InputNormalizer::identity(5, 2),
        &Device::flex(),
    )
    .unwrap();
    assert!(gc.dataset_returns(&ds).is_none());

    // `update` regresses on the batch's returns when it carries them.
    let mut rng = SmallRng::seed_from_u64(4);
    let mut batch = random_batch(&mut rng, PLAIN, 8);
    let returns: Vec<f32> = (0..8).map(|i| 10.0 + i as f32).collect();
    let (mut a, mut b) = (make(0.0), make(0.0));
    a.update_with_returns(&batch, &returns).unwrap();
    batch.returns = Some(returns.clone());
    let m = b.update(&batch).unwrap().read().unwrap();
    assert!((m.get("return_mean").unwrap() - 13.5).abs() < 1e-5, "{m:?}");
    assert_eq!(a.param_norms(), b.param_norms());
    batch.returns = Some(vec![0.0; 7]);
    assert!(
        b.update(&batch)
            .unwrap_err()
            .to_string()
            .contains("returns")
    );
}

/// AWR's advantages standardised per batch, each member's row on its own: (A − mean) /
/// (std + 1e-5) with the population std, by hand; on by default, off for old checkpoints.
#[test]
fn awr_advantages_are_normalised_per_batch_row() {
    let a = Tensor::<2>::from_data(
        TensorData::new(vec![1.0f32, 2.0, 3.0, 6.0, 5.0, 5.0, 5.0, 5.0], [2, 4]),
        &Device::flex(),
    );
    let n = vec2(awr::normalized_advantages(a));
    // Row 0: mean 3, deviations −2, −1, 0, 3, std √3.5.
    let s = 3.5f64.sqrt() + 1e-5;
    close(&n[..4], &[-2.0 / s, -1.0 / s, 0.0, 3.0 / s], 1e-5);
    // Row 1: no spread, so all zero (the 1e-5 keeps it finite).
    close(&n[4..], &[0.0; 4], 1e-6);
    assert!(
        AwrConfig::default().normalize_advantages,
        "the reference's default"
    );
}
