//! Online TD3 and HIRO (issue 7): the goal algebra on hand-made numbers, the off-policy
//! correction on synthetic data, the replay buffer, TD3 learning inverted-pendulum, and a tiny
//! HIRO run from a config file through `subgoal train`'s entry point, online runs resuming.

use burn::tensor::Device;
use rand::SeedableRng;
use rand::rngs::SmallRng;
use std::path::{Path, PathBuf};
use subgoal::agents::hiro::{
    Hiro, HiroConfig, LowTermination, Segment, best_candidate, candidate_goal_sequence,
    correction_candidates, correction_log_likelihood, goal_transition, intrinsic_reward,
    low_reward_and_mask, relabel_goals,
};
use subgoal::agents::td3::{Td3, Td3Config};
use subgoal::agents::{Agent, AgentDims, Batch};
use subgoal::data::columns;
use subgoal::data::replay::{ReplayBuffer, Transition};
use subgoal::env::vector::VecEnv;
use subgoal::nn::mlp::MlpConfig;
use subgoal::nn::normalizer::InputNormalizer;
use subgoal::train::online::{
    Episodes, OnlineLearner, OnlineSection, OnlineTiming, RolloutPolicy, Td3Learner,
    evaluate_policy, run_steps,
};
use subgoal::train::{ExperimentConfig, TrainOptions};

#[path = "common/children.rs"]
mod children;
#[path = "common/plots.rs"]
mod plots;
use plots::pngs;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("subgoal-hiro-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn goal_transition_and_intrinsic_reward_by_hand() {
    // s = (1, 2), g = (3, −1): target s + g = (4, 1). s' = (2, 0.5) → h = (2, 0.5).
    let mut h = [0.0; 2];
    goal_transition(&[1.0, 2.0], &[3.0, -1.0], &[2.0, 0.5], &mut h);
    assert_eq!(h, [2.0, 0.5]);
    // r = −||s + g − s'|| = −||(2, 0.5)|| = −√4.25.
    let r = intrinsic_reward(&[1.0, 2.0], &[3.0, -1.0], &[2.0, 0.5]);
    assert!((r + 4.25f32.sqrt()).abs() < 1e-6, "{r}");
    // Reaching the target exactly gives 0, and the next goal is 0.
    assert_eq!(
        intrinsic_reward(&[1.0, 2.0], &[3.0, -1.0], &[4.0, 1.0]),
        0.0
    );
    goal_transition(&[1.0, 2.0], &[3.0, -1.0], &[4.0, 1.0], &mut h);
    assert_eq!(h, [0.0, 0.0]);
    // The goal sequence of a candidate keeps the absolute target s_t + g̃ fixed.
    let seq = candidate_goal_sequence(&[1.0, 2.0], &[3.0, -1.0], &[1.0, 2.0, 2.0, 0.5]);
    assert_eq!(seq, vec![3.0, -1.0, 2.0, 0.5]);
    // −½ Σ ||a − μ||²: (1 − 0)² + (0 − 2)² = 5 → −2.5.
    assert_eq!(correction_log_likelihood(&[1.0, 0.0], &[0.0, 2.0]), -2.5);
    assert_eq!(
        best_candidate(&[-3.0, -1.0, -1.0, -2.0]),
        1,
        "first of the tied best"
    );
}

/// What a termination means to the low level: bootstrap through it, mask it, or mask it and
/// charge the worst intrinsic reward for the rest of the episode.
#[test]
fn low_level_terminations_by_hand() {
    use LowTermination::*;
    assert_eq!(
        low_reward_and_mask(-0.5, false, WorstCase, -200.0),
        (-0.5, 1.0)
    );
    assert_eq!(
        low_reward_and_mask(-0.5, true, Bootstrap, -200.0),
        (-0.5, 1.0)
    );
    assert_eq!(low_reward_and_mask(-0.5, true, Mask, -200.0), (-0.5, 0.0));
    assert_eq!(
        low_reward_and_mask(-0.5, true, WorstCase, -200.0),
        (-200.5, 0.0)
    );
    // Bounds (1.0, 0.2), scale 1, γ 0.99: r_worst = −2·√1.04, value 0.99·r_worst / 0.01.
    let config = HiroConfig {
        goal_dims: vec![0, 1],
        goal_bounds: vec![1.0, 0.2],
        low_on_termination: WorstCase,
        ..HiroConfig::default()
    };
    let hiro = Hiro::new(config, 4, 1, &Device::flex()).unwrap();
    let want = 0.99 * -2.0 * 1.04f32.sqrt() / 0.01;
    assert!(
        (hiro.terminal_value() - want).abs() < 1e-2,
        "{}",
        hiro.terminal_value()
    );
    let text = "low_on_termination = \"worst_case\"\ngoal_dims = [0]";
    let parsed: HiroConfig = toml::from_str(text).unwrap();
    assert_eq!(parsed.low_on_termination, WorstCase);
    assert!(toml::from_str::<HiroConfig>("low_on_termination = \"sometimes\"").is_err());
}

#[test]
fn candidates_are_original_delta_and_clipped_gaussians() {
    let mut rng = SmallRng::seed_from_u64(0);
    let c = correction_candidates(&[0.5, -0.5], &[3.0, 0.1], &[1.0, 2.0], 10, 0.5, &mut rng);
    assert_eq!(c.len(), 20);
    assert_eq!(&c[..2], &[0.5, -0.5]);
    assert_eq!(&c[2..4], &[1.0, 0.1], "Δ clipped to the bounds");
    for row in c.chunks(2) {
        assert!(row[0].abs() <= 1.0 && row[1].abs() <= 2.0, "{row:?}");
    }
    let spread = c[4..]
        .chunks(2)
        .map(|r| r[1])
        .fold(0.0f32, |m, x| m.max((x - 0.1).abs()));
    assert!(spread > 0.05, "the Gaussian candidates vary");
}

fn small_td3(dims: AgentDims, seed: u64) -> Td3 {
    let cfg = Td3Config {
        actor: MlpConfig::new(&[32, 32]),
        critic: MlpConfig::new(&[32, 32]),
        seed,
        ..Td3Config::default()
    };
    Td3::new(
        cfg,
        dims,
        InputNormalizer::identity(dims.obs_dim, dims.goal_dim),
        &Device::flex(),
    )
    .unwrap()
}

#[test]
fn correction_picks_the_generating_goal() {
    // A fixed low-level policy generated a segment's actions from a known goal g*; the
    // correction must pick g* over the other candidates.
    let (o, a, k) = (5, 3, 10);
    let goal_idx = [0usize, 1, 2];
    let bounds = [2.0f32, 2.0, 2.0];
    let dims = AgentDims {
        obs_dim: o,
        act_dim: a,
        goal_dim: 3,
    };
    let low = small_td3(dims, 7);
    let mut rng = SmallRng::seed_from_u64(1);
    let states: Vec<f32> = (0..(k + 1) * o)
        .map(|i| ((i * 37 % 17) as f32 / 17.0 - 0.5) * 2.0)
        .collect();
    let g_star = [1.2f32, -0.7, 0.4];
    let generate = |g: &[f32]| -> Vec<f32> {
        // a_i = μ(s_i, g_i) with g_i = s_t + g − s_i (what the low level acted on).
        let sg: Vec<f32> = states[..k * o]
            .chunks(o)
            .flat_map(|s| s[..3].to_vec())
            .collect();
        let goals = candidate_goal_sequence(&states[..3], g, &sg);
        low.act(&states[..k * o], Some(&goals), true).unwrap()
    };
    let actions = generate(&g_star);

    // Case 1: the stored goal is g*; s_{t+c} − s_t (and the samples around it) are elsewhere.
    let seg = Segment {
        obs: &states[..k * o],
        actions: &actions,
        end: &states[k * o..],
        goal: &g_star,
    };
    let (goals, chosen) =
        relabel_goals(&low, &goal_idx, &bounds, &[seg], 10, 0.5, &mut rng).unwrap();
    assert_eq!(chosen, vec![0], "kept the generating (original) goal");
    assert_eq!(goals, g_star.to_vec());

    // Case 2: the stored goal is stale, and the segment ended where g* points
    // (s_{t+c} − s_t = g*), so candidate 1 is the generating goal.
    let mut end = states[k * o..].to_vec();
    for j in 0..3 {
        end[j] = states[j] + g_star[j];
    }
    let stale = [-1.5f32, 1.5, -1.5];
    let seg = Segment {
        obs: &states[..k * o],
        actions: &actions,
        end: &end,
        goal: &stale,
    };
    let (goals, chosen) =
        relabel_goals(&low, &goal_idx, &bounds, &[seg, seg], 10, 0.5, &mut rng).unwrap();
    assert_eq!(chosen, vec![1, 1], "took s_(t+c) − s_t");
    for (g, want) in goals.iter().zip(g_star.iter().cycle()) {
        assert!((g - want).abs() < 1e-5, "{goals:?}");
    }
    // The score is the actions' Gaussian log-likelihood up to a constant: 0 for the goal that
    // generated them, lower the farther a goal's actions are from them.
    let score = |g: &[f32]| correction_log_likelihood(&actions, &generate(g));
    let near: Vec<f32> = g_star.iter().map(|x| x + 0.05).collect();
    let (at, close, far) = (score(&g_star), score(&near), score(&stale));
    assert_eq!(at, 0.0);
    assert!(
        far < close && close < at,
        "g* {at}, near {close}, stale {far}"
    );
    let diff: f32 = actions
        .iter()
        .zip(generate(&stale))
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    assert!(
        (far + 0.5 * diff).abs() < 1e-5,
        "−½‖Δa‖²: {far} vs {}",
        -0.5 * diff
    );
}

#[test]
fn replay_buffer_wraps_around_and_samples_what_it_holds() {
    let dims = AgentDims {
        obs_dim: 2,
        act_dim: 1,
        goal_dim: 1,
    };
    let mut buf = ReplayBuffer::new(3, dims, 5).unwrap();
    for i in 0..5 {
        let x = i as f32;
        let slot = buf
            .push(Transition {
                obs: &[x, x],
                action: &[x],
                reward: x,
                next_obs: &[x + 1.0, x + 1.0],
                mask: 1.0,
                goal: Some(&[10.0 + x]),
                next_goal: Some(&[20.0 + x]),
            })
            .unwrap();
        assert_eq!(slot, i % 3, "ring slot");
    }
    assert_eq!((buf.len(), buf.capacity(), buf.pushed()), (3, 3, 5));
    // Rows 0 and 1 were overwritten by 3 and 4: slot 0 holds 3, slot 1 holds 4, slot 2 holds 2.
    assert_eq!(buf.obs(0), &[3.0, 3.0]);
    assert_eq!(buf.obs(1), &[4.0, 4.0]);
    assert_eq!(buf.reward(2), 2.0);
    let mut batch = Batch::default();
    let slots = buf.sample_into(200, &mut batch).unwrap();
    let next_goals = batch
        .next_goals
        .clone()
        .expect("a goal buffer's next goals");
    batch.check("test", dims).unwrap();
    let mut seen = [false; 5];
    for (row, &s) in slots.iter().enumerate() {
        let r = batch.rewards[row];
        assert!((2.0..=4.0).contains(&r), "only held rows are drawn");
        assert_eq!(batch.obs[row * 2], r);
        assert_eq!(batch.next_obs[row * 2], r + 1.0);
        assert_eq!(batch.goals.as_ref().unwrap()[row], 10.0 + r);
        assert_eq!(next_goals[row], 20.0 + r);
        assert_eq!(buf.reward(s), r);
        seen[r as usize] = true;
    }
    assert!(seen[2] && seen[3] && seen[4], "every held row is drawn");
    // Same seed, same stream.
    let mut again = ReplayBuffer::new(3, dims, 5).unwrap();
    for i in 0..5 {
        let x = i as f32;
        again
            .push(Transition {
                obs: &[x, x],
                action: &[x],
                reward: x,
                next_obs: &[x + 1.0, x + 1.0],
                mask: 1.0,
                goal: Some(&[10.0 + x]),
                next_goal: Some(&[20.0 + x]),
            })
            .unwrap();
    }
    assert_eq!(again.sample_slots(200).unwrap(), slots);
    // Wrong widths are errors.
    assert!(
        buf.push(Transition {
            obs: &[0.0],
            action: &[0.0],
            reward: 0.0,
            next_obs: &[0.0, 0.0],
            mask: 1.0,
            goal: Some(&[0.0]),
            next_goal: None,
        })
        .is_err()
    );
    assert!(ReplayBuffer::new(0, dims, 0).is_err());

    let next = Transition {
        obs: &[9.0, 9.0],
        action: &[9.0],
        reward: 9.0,
        next_obs: &[9.0, 9.0],
        mask: 0.0,
        goal: Some(&[9.0]),
        next_goal: None,
    };
    // Saved and restored (the wrapped ring, slot for slot), then pushed on from the same
    // slot; a restored buffer samples on from the saved stream.
    let dir = tmp("replay-file");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("replay.bin");
    buf.save(&file, None).unwrap();
    let mut back = ReplayBuffer::new(3, dims, 99).unwrap();
    back.restore(&file, 5).unwrap();
    assert_eq!((back.len(), back.pushed()), (3, 5));
    let mut b2 = Batch::default();
    let mut fresh = ReplayBuffer::new(3, dims, 99).unwrap();
    fresh.restore(&file, 5).unwrap();
    assert_eq!(
        fresh.sample_into(50, &mut b2).unwrap(),
        buf.sample_slots(50).unwrap(),
        "the saved stream drives sampling, not the seed given to restore"
    );
    for slot in 0..3 {
        assert_eq!(back.obs(slot), buf.obs(slot));
        assert_eq!(back.action(slot), buf.action(slot));
        assert_eq!(back.reward(slot), buf.reward(slot));
    }
    assert_eq!(
        back.push(next).unwrap(),
        buf.push(next).unwrap(),
        "the ring goes on"
    );
    // A partly filled buffer round-trips too.
    let mut part = ReplayBuffer::new(10, dims, 1).unwrap();
    part.push(next).unwrap();
    part.save(&file, None).unwrap();
    let mut back = ReplayBuffer::new(10, dims, 1).unwrap();
    back.restore(&file, 1).unwrap();
    assert_eq!((back.len(), back.obs(0)), (1, &[9.0f32, 9.0][..]));
    // Damage and mismatches are errors naming the file.
    let err = |b: &mut ReplayBuffer| b.restore(&file, 0).unwrap_err().to_string();
    let e = err(&mut ReplayBuffer::new(11, dims, 0).unwrap());
    assert!(e.contains("replay.bin") && e.contains("capacity"), "{e}");
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() - 4]).unwrap();
    let e = err(&mut ReplayBuffer::new(10, dims, 0).unwrap());
    assert!(e.contains("truncated"), "{e}");
    std::fs::write(&file, b"not a buffer at all").unwrap();
    let e = err(&mut ReplayBuffer::new(10, dims, 0).unwrap());
    assert!(e.contains("replay.bin") && e.contains("magic"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

struct Uniform(SmallRng);

impl RolloutPolicy for Uniform {
    fn act(&mut self, obs: &[f32]) -> subgoal::Result<Vec<f32>> {
        use rand::Rng;
        Ok((0..obs.len() / 4)
            .map(|_| self.0.random_range(-1.0..=1.0))
            .collect())
    }
}

#[test]
fn td3_balances_inverted_pendulum() {
    let online = OnlineSection {
        warmup: 1000,
        ..OnlineSection::default()
    };
    let cfg = Td3Config {
        actor: MlpConfig::new(&[64, 64]),
        critic: MlpConfig::new(&[64, 64]),
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        ..Td3Config::default()
    };
    let mut learner = Td3Learner::new(cfg, 4, 1, 100_000, 3, &Device::flex()).unwrap();
    let mut venv = VecEnv::new("inverted-pendulum", 1, 1, 11).unwrap();
    let mut timing = OnlineTiming::default();
    let mut returns = Vec::new();
    run_steps(
        &mut learner,
        &mut venv,
        &mut Episodes::new(1),
        &online,
        64,
        0,
        8000,
        &mut timing,
        None,
        |tick| {
            tick.latest.clear();
            Ok(true)
        },
        |_, r, _, _| {
            returns.push(r);
            Ok(())
        },
    )
    .unwrap();
    assert!(timing.updates >= 6000, "{timing:?}");
    let mut policy = learner.policy(5);
    let trained = evaluate_policy(policy.as_mut(), "inverted-pendulum", 5, 1, 99).unwrap();
    let random = evaluate_policy(
        &mut Uniform(SmallRng::seed_from_u64(0)),
        "inverted-pendulum",
        5,
        1,
        99,
    )
    .unwrap();
    eprintln!(
        "TD3 inverted-pendulum: eval {:.1} vs random {:.1}; last training episodes {:?}",
        trained.return_mean,
        random.return_mean,
        &returns[returns.len().saturating_sub(5)..]
    );
    assert!(
        trained.return_mean > 5.0 * random.return_mean.max(1.0) && trained.return_mean > 30.0,
        "TD3 {:.1} vs random {:.1}",
        trained.return_mean,
        random.return_mean
    );
}

const TINY_HIRO: &str = r#"
[env]
name = "inverted-pendulum"

[online]
algorithm = "hiro"
warmup = 200
envs = 2

[online.hiro]
goal_dims = [0, 1]
goal_bounds = [1.0, 0.2]
low_buffer = 5000
high_buffer = 1000
low = { actor = { hidden = [16] }, critic = { hidden = [16] } }
high = { actor = { hidden = [16] }, critic = { hidden = [16] } }

[train]
steps = 600
batch_size = 32
log_every = 100
eval_every = 300
eval_episodes = 2
checkpoint_every = 1000
"#;

/// Writes `config` into `dir` and trains it quietly into `dir/run`.
fn train_config(dir: &Path, config: &str) -> (PathBuf, subgoal::train::TrainSummary) {
    std::fs::create_dir_all(dir).unwrap();
    let file = dir.join("config.toml");
    std::fs::write(&file, config).unwrap();
    let run = dir.join("run");
    let summary = subgoal::train::train(&TrainOptions {
        config: Some(file),
        out: run.clone(),
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap();
    (run, summary)
}

fn lines(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn tiny_hiro_run_trains_checkpoints_and_writes_metrics() {
    let dir = tmp("run");
    let (run, summary) = train_config(&dir, TINY_HIRO);
    assert_eq!(summary.step, 600);
    let ckpt = summary.checkpoint.expect("a checkpoint at the end");
    for f in [
        "hiro.json",
        "train_state.json",
        "low/agent.json",
        "high/agent.json",
    ] {
        assert!(ckpt.join(f).exists(), "{f}");
    }
    let l = lines(&run);
    let kind = |k: &str| l.iter().filter(|v| v["kind"] == k).count();
    assert!(kind("episode") >= 2, "episodes logged");
    assert!(kind("train") >= 3, "train lines");
    assert_eq!(kind("eval"), 2, "evaluations at 300 and 600");
    let train = l.iter().rev().find(|v| v["kind"] == "train").unwrap();
    for key in ["low_critic_loss", "high_updates", "env_steps_per_s"] {
        assert!(train[key].as_f64().unwrap().is_finite(), "{key}: {train}");
    }
    assert!(
        l.iter()
            .any(|v| v["kind"] == "train" && v.get("high_critic_loss").is_some()),
        "the high level trained"
    );
    assert!(run.join("plots/reward_per_episode.png").exists());
    // Where the time went, with what the checkpoint's replay files wrote (one, at the end:
    // written whole, nothing before it to link from).
    let timing: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("timing.json")).unwrap()).unwrap();
    assert!(timing["checkpoint_s"].as_f64().unwrap() > 0.0, "{timing}");
    assert!(
        timing["checkpoint_written_bytes"].as_u64().unwrap() > 0,
        "{timing}"
    );
    assert_eq!(
        timing["checkpoint_reused_bytes"].as_u64(),
        Some(0),
        "{timing}"
    );
    // The run folder evaluates, and the checkpoint loads into an agent that acts the same.
    let report = subgoal::train::eval_run(&run, Some(2), None).unwrap();
    assert_eq!(report.episodes, 2);
    assert!(report.return_mean.is_finite());
    let a = Hiro::from_checkpoint(&ckpt, &Device::flex()).unwrap();
    let b = Hiro::from_checkpoint(&ckpt, &Device::flex()).unwrap();
    let obs = [0.01f32, -0.02, 0.0, 0.1];
    let act = |h: &Hiro| {
        let mut r = h.rollout(1);
        let mut rng = SmallRng::seed_from_u64(0);
        h.act_with(
            &mut r,
            &obs,
            subgoal::agents::hiro::ActMode::Deterministic,
            &mut rng,
        )
        .unwrap()
    };
    assert_eq!(act(&a), act(&b));
    // ... and holds the trained networks: a fresh agent from the run's own config (same seed)
    // acts otherwise.
    let cfg = ExperimentConfig::load(&run.join("config.toml")).unwrap();
    let fresh = Hiro::new(cfg.online.unwrap().hiro, 4, 1, &Device::flex()).unwrap();
    assert_ne!(act(&a), act(&fresh), "the checkpoint is the trained agent");

    // The run resumes to 900 steps with both levels' buffers: the low buffer holds one row
    // per env step so far (600 restored + the new ones), and both levels' update counts go
    // on from the checkpoint's.
    let before = (a.low.steps(), a.high.steps());
    let (lo, hi) = (
        |v: &serde_json::Value| v["low_buffer"].as_f64().unwrap(),
        |v: &serde_json::Value| v["high_buffer"].as_f64().unwrap(),
    );
    let high_at_600 = hi(train);
    let resumed = resume(&run, Some(900));
    assert_eq!((resumed.start_step, resumed.step), (600, 900));
    let l = lines(&run);
    let after: Vec<&serde_json::Value> = l
        .iter()
        .filter(|v| v["kind"] == "train" && v["step"].as_u64().unwrap() > 600)
        .collect();
    assert!(!after.is_empty());
    for v in &after {
        assert_eq!(
            lo(v),
            v["step"].as_f64().unwrap(),
            "one low row per env step: {v}"
        );
        assert!(hi(v) > high_at_600, "the high buffer kept its rows: {v}");
    }
    let c = Hiro::from_checkpoint(&run.join("checkpoint"), &Device::flex()).unwrap();
    assert_eq!(
        c.low.steps(),
        before.0 + 300,
        "one low update per env step after warm-up"
    );
    assert!(c.high.steps() > before.1);
    let steps: Vec<u64> = l.iter().map(|v| v["step"].as_u64().unwrap()).collect();
    assert!(
        steps.windows(2).all(|w| w[0] <= w[1]),
        "one history: {steps:?}"
    );
    // ... and it trained exactly as a run of 900 steps never stopped: both copies went on
    // with their episodes, goals and open segments, every stream where it stood.
    let (whole, _) = train_config(
        &dir.join("whole"),
        &TINY_HIRO.replace("steps = 600", "steps = 900"),
    );
    assert_same_run(&run, &whole, None);

    // Refused, naming what to fix: an edited [online.hiro] (a resume would silently keep
    // the checkpoint's settings), and damaged segments (a length-0 one would panic the
    // off-policy correction).
    let edited = dir.join("edited");
    copy_dir(&run, &edited);
    edit_config(&edited, "high_buffer = 1000", "high_buffer = 400");
    let e = try_resume(&edited, Some(1200)).unwrap_err().to_string();
    assert!(e.contains("online.hiro") && e.contains("hiro.json"), "{e}");
    let damaged = dir.join("damaged");
    copy_dir(&run, &damaged);
    let segments = damaged.join("checkpoint/high_segments.bin");
    // A well-formed file (its chunk hashes fit) with a segment of length 0 …
    let (meta, mut columns) = columns::read_columns(&segments).unwrap();
    let rows = meta["rows"].as_u64().unwrap() as usize;
    let lengths = &mut columns.iter_mut().find(|(n, _)| n == "lengths").unwrap().1;
    *lengths.last_mut().unwrap() = 0.0;
    let borrowed: Vec<(&str, &[f32])> = columns
        .iter()
        .map(|(n, c)| (n.as_str(), c.as_slice()))
        .collect();
    columns::write_columns(&segments, meta, rows, &borrowed, None).unwrap();
    let e = try_resume(&damaged, Some(1200)).unwrap_err().to_string();
    assert!(
        e.contains("high_segments.bin") && e.contains("lengths"),
        "{e}"
    );
    // … and a damaged chunk (one float changed), caught by its hash, naming the chunk file.
    let damaged = dir.join("damaged-chunk");
    copy_dir(&run, &damaged);
    let chunk = damaged.join("checkpoint/low_replay.bin.0000");
    let mut bytes = std::fs::read(&chunk).unwrap();
    bytes[40] ^= 0x10;
    std::fs::write(&chunk, bytes).unwrap();
    let e = try_resume(&damaged, Some(1200)).unwrap_err().to_string();
    assert!(
        e.contains("low_replay.bin.0000") && e.contains("hash") && e.contains("damaged"),
        "{e}"
    );
    // A damaged rollout in flight (a segment position past c, an open segment of the wrong
    // length) is an error naming learner.json, not a panic or a write past a segment.
    for (name, damage) in [("position", "t"), ("open-segment", "open")] {
        let case = dir.join(name);
        copy_dir(&run, &case);
        let file = case.join("checkpoint/learner.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        match damage {
            "t" => v["rollout"]["t"][0] = 99.into(),
            _ => {
                let t = v["rollout"]["t"].as_array().unwrap();
                let i = t
                    .iter()
                    .position(|t| t.as_u64() > Some(0))
                    .expect("a segment in flight");
                v["agent"]["open"][i]["obs"].as_array_mut().unwrap().pop();
            }
        }
        std::fs::write(&file, v.to_string()).unwrap();
        let e = try_resume(&case, Some(1200)).unwrap_err().to_string();
        assert!(
            e.contains("learner.json") && e.contains("segment"),
            "{name}: {e}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A TD3 online config with tiny networks: `online` and `train` are the sections' other
/// lines.
fn tiny_td3(env: &str, online: &str, train: &str) -> String {
    format!(
        r#"[env]
name = "{env}"

[online]
algorithm = "td3"
{online}
[online.td3]
actor = {{ hidden = [16, 16] }}
critic = {{ hidden = [16, 16] }}

[train]
batch_size = 32
eval_episodes = 2
{train}
"#
    )
}

/// `subgoal train --resume` on `run` (optionally with `--steps`).
fn resume(run: &Path, steps: Option<u64>) -> subgoal::train::TrainSummary {
    try_resume(run, steps).unwrap()
}

fn try_resume(run: &Path, steps: Option<u64>) -> subgoal::Result<subgoal::train::TrainSummary> {
    subgoal::train::train(&TrainOptions {
        out: run.to_path_buf(),
        resume: true,
        steps,
        quiet: true,
        ..TrainOptions::default()
    })
}

/// A file's bytes with burn's parameter ids (`param_id`, a random CBOR u64: marker 0x1b,
/// then 8 bytes) zeroed: a module loaded from a checkpoint gets fresh ids, and they are all
/// that differs between two `.bpk` files of the same weights.
fn without_param_ids(mut bytes: Vec<u8>) -> Vec<u8> {
    let key = b"param_id";
    let mut i = 0;
    while i + key.len() + 9 <= bytes.len() {
        if &bytes[i..i + key.len()] == key {
            let at = i + key.len() + 1;
            bytes[at..at + 8].fill(0);
            i = at + 8;
        } else {
            i += 1;
        }
    }
    bytes
}

/// Asserts that `run` (stopped and resumed) trained exactly as `whole` (never stopped): the
/// same episode and train lines (throughput aside), the same checkpoint files byte for byte
/// (`train_state.json` aside: a stopped run also evaluates where it stopped, which can move
/// its best score), and the same recording. `interrupted_at`: the step a Ctrl-C stopped
/// `run` at, whose extra train line (logged off the cadence) is not compared.
/// A run's metrics lines but its evaluations, without their wall-clock rates.
fn history(run: &Path) -> Vec<serde_json::Value> {
    lines(run)
        .into_iter()
        .filter(|v| v["kind"] != "eval")
        .map(|mut v| {
            v.as_object_mut().unwrap().remove("env_steps_per_s");
            v.as_object_mut().unwrap().remove("elapsed_s");
            v
        })
        .collect()
}

fn assert_same_run(run: &Path, whole: &Path, interrupted_at: Option<u64>) {
    let (mut ours, theirs) = (history(run), history(whole));
    if let Some(step) = interrupted_at {
        let at = |v: &serde_json::Value| v["kind"] == "train" && v["step"] == step;
        if !theirs.iter().any(at) {
            ours.retain(|v| !at(v));
        }
    }
    assert_eq!(ours.len(), theirs.len(), "as many lines");
    for (a, b) in ours.iter().zip(&theirs) {
        assert_eq!(a, b, "the resumed run's history is the unstopped one's");
    }
    let mut compared = 0;
    let mut files = vec![whole.join("checkpoint")];
    while let Some(dir) = files.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                files.push(path);
                continue;
            }
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            if name == "train_state.json" || name == "replay.hdf5" {
                continue;
            }
            let mine = run.join(path.strip_prefix(whole).unwrap());
            assert!(
                without_param_ids(std::fs::read(&mine).unwrap())
                    == without_param_ids(std::fs::read(&path).unwrap()),
                "{} differs from the unstopped run's",
                mine.display()
            );
            compared += 1;
        }
    }
    assert!(compared >= 5, "{compared} checkpoint files compared");
    let recording = whole.join("replay.hdf5");
    if recording.exists() {
        let (a, b) = (
            subgoal::data::d4rl::load(&run.join("replay.hdf5")).unwrap(),
            subgoal::data::d4rl::load(&recording).unwrap(),
        );
        assert_eq!(a.observations().as_slice(), b.observations().as_slice());
        assert_eq!(a.actions().as_slice(), b.actions().as_slice());
        assert_eq!(a.rewards(), b.rewards());
        assert_eq!(a.terminals(), b.terminals());
        assert_eq!(a.timeouts(), b.timeouts(), "the episodes in flight went on");
        assert_eq!(
            a.next_observations().unwrap().as_slice(),
            b.next_observations().unwrap().as_slice()
        );
    }
}

#[test]
fn online_td3_resumes_with_its_buffer_and_recording() {
    let _hdf5 = children::writing_hdf5();
    // One run stopped at step 400 as if killed, then resumed to 600, against the same run
    // never stopped: the resumed one trains from its checkpoint's agent and 400-row buffer
    // (every train line's buffer count is the env step), takes the same number of updates,
    // logs one history, and its recording holds all 600 transitions.
    let config = tiny_td3(
        "inverted-pendulum",
        "warmup = 100\nrecord_dataset = true",
        "steps = 600\nlog_every = 100\neval_every = 300\ncheckpoint_every = 200",
    );
    let dir = tmp("td3-resume");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("config.toml"), &config).unwrap();
    let train = |out: &Path, stop_after: Option<u64>| {
        subgoal::train::train(&TrainOptions {
            config: Some(dir.join("config.toml")),
            out: out.to_path_buf(),
            stop_after,
            quiet: true,
            ..TrainOptions::default()
        })
        .unwrap()
    };
    let (whole, run) = (dir.join("whole"), dir.join("run"));
    train(&whole, None);
    assert_eq!(train(&run, Some(400)).step, 400);
    let kept = dir.join("kept");
    copy_dir(&run, &kept);

    let summary = resume(&run, None);
    assert_eq!((summary.start_step, summary.step), (400, 600));
    assert_same_run(&run, &whole, None);
    // The best evaluation's policy is kept apart from the checkpoint (no buffers) and
    // evaluates to its score again.
    let best = subgoal::train::checkpoint::load_best(&whole.join("best")).unwrap();
    assert!(!whole.join("best/replay.bin").exists());
    let again = subgoal::train::runner::eval_saved(
        &whole,
        subgoal::train::checkpoint::Saved::Best,
        None,
        None,
    )
    .unwrap();
    assert_eq!(again.return_mean, best.score);
    let l = lines(&run);
    let steps: Vec<u64> = l.iter().map(|v| v["step"].as_u64().unwrap()).collect();
    assert!(
        steps.windows(2).all(|w| w[0] <= w[1]),
        "one history: {steps:?}"
    );
    let train_lines: Vec<&serde_json::Value> = l.iter().filter(|v| v["kind"] == "train").collect();
    assert_eq!(
        train_lines
            .iter()
            .map(|v| v["step"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        vec![100, 200, 300, 400, 500, 600]
    );
    for v in &train_lines {
        assert_eq!(
            v["buffer"].as_f64(),
            v["step"].as_f64(),
            "the buffer holds every step so far: {v}"
        );
    }
    // (`stop_after` ends a run as its last step, evaluation included.)
    let evals: Vec<u64> = l
        .iter()
        .filter(|v| v["kind"] == "eval")
        .map(|v| v["step"].as_u64().unwrap())
        .collect();
    assert_eq!(evals, vec![300, 400, 600]);
    let load = |run: &Path| {
        subgoal::agents::registry::load_checkpoint(&run.join("checkpoint"), &Device::flex())
            .unwrap()
    };
    assert_eq!(
        load(&run).steps(),
        load(&whole).steps(),
        "the same updates in all"
    );
    let ds = subgoal::data::d4rl::load(&run.join("replay.hdf5")).unwrap();
    assert_eq!(ds.len(), 600, "the recording went on");
    let first = subgoal::data::d4rl::load(&kept.join("replay.hdf5")).unwrap();
    assert_eq!(
        ds.observations().as_slice()[..first.len() * 4],
        *first.observations().as_slice(),
        "the first 400 rows are the stopped run's"
    );
    // At its steps already: nothing to train, nothing rewritten.
    let done = resume(&run, None);
    assert_eq!((done.start_step, done.step), (600, 600));
    // The recording lives in the checkpoint (written with it, atomically) and the run
    // folder's replay.hdf5 is the same file, linked: a stop between the checkpoint's rename
    // and that link leaves a stale run-folder copy, and the resume still goes on from the
    // checkpoint's.
    use std::os::unix::fs::MetadataExt;
    let ino = |p: PathBuf| std::fs::metadata(p).unwrap().ino();
    assert_eq!(
        ino(run.join("replay.hdf5")),
        ino(run.join("checkpoint/replay.hdf5"))
    );
    let stale = dir.join("stale");
    copy_dir(&kept, &stale);
    std::fs::copy(dir.join("whole/replay.hdf5"), stale.join("replay.hdf5")).unwrap();
    resume(&stale, None);
    let ds = subgoal::data::d4rl::load(&stale.join("replay.hdf5")).unwrap();
    assert_eq!(ds.len(), 600);
    assert_eq!(
        ds.observations().as_slice()[..first.len() * 4],
        *first.observations().as_slice(),
        "the stopped run's rows, from its checkpoint"
    );

    // A checkpoint without the episodes in flight and the learner's and agent's streams (as
    // an earlier version wrote them), or a resume with another number of env copies, still
    // continues: fresh episodes, the experience and recording kept.
    let older = |r: &Path| {
        for f in ["rollout.json", "learner.json"] {
            std::fs::remove_file(r.join("checkpoint").join(f)).unwrap();
        }
        // An earlier version's train_state.json does not record `online_files` either.
        let state = r.join("checkpoint/train_state.json");
        let mut s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
        assert_eq!(
            s.as_object_mut().unwrap().remove("online_files"),
            Some(serde_json::Value::Bool(true))
        );
        std::fs::write(&state, s.to_string()).unwrap();
        let meta = r.join("checkpoint/agent.json");
        let mut agent: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&meta).unwrap()).unwrap();
        assert!(
            agent
                .as_object_mut()
                .unwrap()
                .remove("act_stream")
                .is_some()
        );
        std::fs::write(&meta, agent.to_string()).unwrap();
    };
    let two_copies = |r: &Path| edit_config(r, "envs = 1", "envs = 2");
    let cases: [(&str, &dyn Fn(&Path)); 2] = [("older", &older), ("two-copies", &two_copies)];
    for (name, change) in cases {
        let case = dir.join(name);
        copy_dir(&kept, &case);
        change(&case);
        let summary = resume(&case, None);
        assert_eq!((summary.start_step, summary.step), (400, 600), "{name}");
        let ds = subgoal::data::d4rl::load(&case.join("replay.hdf5")).unwrap();
        assert_eq!(ds.len(), 600, "{name}");
        assert_eq!(
            ds.observations().as_slice()[..first.len() * 4],
            *first.observations().as_slice(),
            "{name}: the stopped run's rows"
        );
        let episodes = |r: &Path| -> Vec<serde_json::Value> {
            lines(r)
                .into_iter()
                .filter(|v| v["kind"] == "episode")
                .map(|mut v| {
                    // Wall-clock: differs between any two runs.
                    v.as_object_mut().unwrap().remove("elapsed_s");
                    v
                })
                .collect()
        };
        assert_ne!(
            episodes(&case),
            episodes(&run),
            "{name}: fresh episodes, not the exact continuation"
        );
    }

    // Refusals name the file and the fix, and leave the run as it was.
    let refused = |name: &str, damage: &dyn Fn(&Path), want: &[&str]| {
        let case = dir.join(name);
        copy_dir(&kept, &case);
        damage(&case);
        let config_before = std::fs::read(case.join("config.toml")).unwrap();
        let metrics_before = std::fs::read(case.join("metrics.jsonl")).unwrap();
        let e = try_resume(&case, None).unwrap_err().to_string();
        for w in want {
            assert!(e.contains(w), "{name}: {w:?} in {e}");
        }
        assert_eq!(
            std::fs::read(case.join("config.toml")).unwrap(),
            config_before,
            "{name}"
        );
        assert_eq!(
            std::fs::read(case.join("metrics.jsonl")).unwrap(),
            metrics_before,
            "{name}"
        );
    };
    refused(
        "no-buffer",
        &|r| std::fs::remove_file(r.join("checkpoint/replay.bin")).unwrap(),
        &["replay.bin", "init_from"],
    );
    refused(
        "short-recording",
        &|r| {
            std::fs::copy(
                dir.join("whole/replay.hdf5"),
                r.join("checkpoint/replay.hdf5"),
            )
            .map(|_| ())
            .unwrap()
        },
        &[
            "replay.hdf5",
            "600 transitions",
            "step 400",
            "record_dataset = false",
        ],
    );
    refused(
        "other-buffer-size",
        &|r| edit_config(r, "buffer_size = 1000000", "buffer_size = 5000"),
        &["replay.bin", "capacity", "config.toml"],
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_finished_run_of_several_env_copies_resumes_as_done() {
    // Three copies step together, so a 301-step run ends at step 303: resuming it (as a
    // requeued job always does) trains nothing rather than calling the run too long.
    let dir = tmp("copies-done");
    let (run, summary) = train_config(
        &dir,
        &tiny_td3(
            "inverted-pendulum",
            "envs = 3\nwarmup = 30",
            "steps = 301\neval_every = 0\ncheckpoint_every = 1000",
        ),
    );
    assert_eq!(summary.step, 303);
    let again = resume(&run, None);
    assert_eq!((again.start_step, again.step), (303, 303));
    // A --steps well below the checkpoint is still an error.
    let e = try_resume(&run, Some(100)).unwrap_err().to_string();
    assert!(e.contains("step 303"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `subgoal train` of a long tiny TD3 run (`online`: its [online] lines) into `out` with
/// `extra` arguments, Ctrl-C'd once `watch` has trained past 300 env steps: the config file,
/// the exit status and stderr.
fn interrupted_train(
    dir: &Path,
    online: &str,
    out: &Path,
    extra: &[&str],
    watch: &Path,
) -> (PathBuf, std::process::ExitStatus, String) {
    std::fs::create_dir_all(dir).unwrap();
    let cfg = dir.join("config.toml");
    let config = tiny_td3(
        "inverted-pendulum",
        online,
        "steps = 10000000\nlog_every = 50\neval_every = 0\ncheckpoint_every = 10000000",
    );
    std::fs::write(&cfg, config).unwrap();
    let mut args = vec![
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let _children = children::spawning();
    let (status, stderr) = children::interrupt_when(
        &args,
        &dir.join("stderr.txt"),
        || children::trained_to(watch, 300),
        std::time::Duration::from_secs(300),
    );
    (cfg, status, stderr)
}

#[test]
fn ctrl_c_keeps_an_online_runs_step_buffer_and_recording() {
    // A long TD3 run under the CLI, Ctrl-C'd past 300 env steps: exit 130, a checkpoint of
    // the step it stopped at with the buffer, and a recording of exactly that many steps;
    // the resume goes on from there with all of it, exactly.
    let dir = tmp("ctrl-c");
    let run = dir.join("run");
    let (cfg, status, stderr) =
        interrupted_train(&dir, "warmup = 100\nrecord_dataset = true", &run, &[], &run);
    let _hdf5 = children::writing_hdf5();
    assert_eq!(status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("--resume"), "{stderr}");
    let stopped = subgoal::train::checkpoint::load_state(&run.join("checkpoint"))
        .unwrap()
        .step;
    assert!(stopped >= 300, "{stopped}");
    let recorded = subgoal::data::d4rl::load(&run.join("replay.hdf5")).unwrap();
    assert_eq!(
        recorded.len() as u64,
        stopped,
        "the recording holds every step"
    );
    let last = lines(&run)
        .into_iter()
        .rev()
        .find(|l| l["kind"] == "train")
        .unwrap();
    assert_eq!(last["step"].as_u64(), Some(stopped));
    assert_eq!(last["buffer"].as_f64(), Some(stopped as f64));

    let resumed = resume(&run, Some(stopped + 100));
    assert_eq!((resumed.start_step, resumed.step), (stopped, stopped + 100));
    let last = lines(&run)
        .into_iter()
        .rev()
        .find(|l| l["kind"] == "train")
        .unwrap();
    assert_eq!(last["buffer"].as_f64(), Some((stopped + 100) as f64));
    let recorded = subgoal::data::d4rl::load(&run.join("replay.hdf5")).unwrap();
    assert_eq!(recorded.len() as u64, stopped + 100);
    // Wherever the Ctrl-C landed (mid-episode, as a rule), the resumed run is the run that
    // was never stopped.
    let whole = dir.join("whole");
    subgoal::train::train(&TrainOptions {
        config: Some(cfg.clone()),
        out: whole.clone(),
        stop_after: Some(stopped + 100),
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap();
    assert_same_run(&run, &whole, Some(stopped));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Replaces `from` (which must be there) by `to` in `run`'s config.toml.
fn edit_config(run: &Path, from: &str, to: &str) {
    let path = run.join("config.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains(from), "{from:?} in {text}");
    std::fs::write(&path, text.replace(from, to)).unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

fn toml_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn every_online_config_parses_and_round_trips() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let envs = [
        "inverted_pendulum",
        "walker2d",
        "ant",
        "reacher",
        "halfcheetah",
        "antmaze",
    ];
    for sub in ["hiro", "td3"] {
        let files = toml_files(&root.join(sub));
        for env in envs {
            assert!(
                files.contains(&root.join(sub).join(format!("{env}.toml"))),
                "configs/{sub}/{env}.toml missing"
            );
        }
        for f in files {
            let cfg = ExperimentConfig::load(&f).unwrap_or_else(|e| panic!("{e}"));
            let online = cfg.online.as_ref().expect("an [online] section");
            assert_eq!(online.algorithm.name(), sub, "{}", f.display());
            let text = cfg.resolved_toml().unwrap();
            let again = ExperimentConfig::parse(&text, Path::new("config.toml"))
                .unwrap_or_else(|e| panic!("{}: {e}\n{text}", f.display()));
            assert_eq!(again.resolved_toml().unwrap(), text);
        }
    }
    // TD3 and HIRO configs of an env share the budget.
    for env in envs {
        let h = ExperimentConfig::load(&root.join(format!("hiro/{env}.toml"))).unwrap();
        let t = ExperimentConfig::load(&root.join(format!("td3/{env}.toml"))).unwrap();
        assert_eq!(h.train, t.train, "{env}");
        assert_eq!(h.env, t.env, "{env}");
    }
}

#[test]
fn online_config_errors_name_the_key() {
    let bad = |text: &str| {
        ExperimentConfig::parse(text, Path::new("exp.toml"))
            .unwrap_err()
            .to_string()
    };
    let msg = bad(&format!("{TINY_HIRO}\n[agent]\nkind = \"td3\"\n"));
    assert!(msg.contains("[agent]") && msg.contains("exp.toml"), "{msg}");
    let msg = bad(&TINY_HIRO.replace("goal_dims = [0, 1]", "goal_dims = [0, 1]\ngoal_dimz = 2"));
    assert!(
        msg.contains("goal_dimz") && msg.contains("exp.toml:"),
        "{msg}"
    );
    let msg = bad(&TINY_HIRO.replace("goal_dims = [0, 1]", "goal_dims = [0, 9]"));
    assert!(msg.contains("goal_dims") && msg.contains("past"), "{msg}");
    let msg = bad(&TINY_HIRO.replace("goal_bounds = [1.0, 0.2]", "goal_bounds = [1.0, 0.2, 3.0]"));
    assert!(msg.contains("goal_bounds"), "{msg}");
    let msg = bad(&TINY_HIRO.replace("envs = 2", "envs = 0"));
    assert!(msg.contains("envs"), "{msg}");
    let msg = bad(&TINY_HIRO.replace("[online.hiro]", "[online.hiro]\nseed = 4"));
    assert!(msg.contains("train.seed"), "{msg}");
    // An offline config still needs its [agent].
    let msg = bad("[env]\nname = \"hopper\"\n[dataset]\npath = \"x.hdf5\"\n");
    assert!(msg.contains("[agent]"), "{msg}");
    // HiroConfig's own checks.
    assert!(HiroConfig::default().resolve(4).is_ok());
    assert!(
        HiroConfig {
            c: 0,
            ..HiroConfig::default()
        }
        .resolve(4)
        .is_err()
    );
}

#[test]
fn online_td3_records_its_experience_as_a_d4rl_dataset_and_stops_at_a_return() {
    let _hdf5 = children::writing_hdf5();
    // Two hopper copies side by side, tiny networks: the recorded replay holds every step
    // (warm-up included) with each episode's rows contiguous (s' of a row is s of the next
    // inside an episode), ends marked as D4RL does, and the run stops at its first
    // evaluation because any return reaches the target.
    let dir = tmp("record");
    let (run, summary) = train_config(
        &dir,
        &tiny_td3(
            "hopper",
            "envs = 2\nthreads = 2\nwarmup = 100\nrecord_dataset = true\nstop_at_return = -1000.0",
            "steps = 2000\neval_every = 300\ncheckpoint_every = 100",
        ),
    );
    assert_eq!(summary.step, 300, "stopped at the first evaluation");
    assert!(
        summary.checkpoint.is_some(),
        "the policy at the target is kept"
    );
    let ds = subgoal::data::d4rl::load(&run.join("replay.hdf5")).unwrap();
    assert_eq!(ds.len(), 300);
    let next = ds.next_observations().expect("s' recorded");
    let mut ends = 0;
    for e in ds.episodes() {
        for t in e.start..e.last() {
            assert_eq!(next.row(t), ds.obs(t + 1), "row {t} of episode {e:?}");
            assert!(!ds.terminals()[t] && !ds.timeouts()[t]);
        }
        // Every episode ends in a fall (terminal) or a cut (timeout): none is left open.
        assert!(e.terminal || e.timeout, "{e:?}");
        ends += 1;
    }
    assert!(ends >= 2, "both copies' episodes are in the file");
    // The run reached its stop_at_return: a resume has nothing to train and keeps that
    // checkpoint (the policy at that level).
    let state =
        |run: &Path| subgoal::train::checkpoint::load_state(&run.join("checkpoint")).unwrap();
    assert!(state(&run).reached_return.is_some());
    let before = std::fs::read(run.join("checkpoint/train_state.json")).unwrap();
    let again = resume(&run, None);
    assert_eq!((again.start_step, again.step), (300, 300));
    assert_eq!(
        std::fs::read(run.join("checkpoint/train_state.json")).unwrap(),
        before
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn online_td3_continues_from_an_earlier_runs_agent() {
    let _hdf5 = children::writing_hdf5();
    // A short TD3 run, then one that starts from its agent and takes no updates (the whole
    // budget is warm-up): its checkpoint is the first run's agent, step count included.
    let config = |extra: &str, steps: u64, warmup: u64| {
        tiny_td3(
            "inverted-pendulum",
            &format!("warmup = {warmup}\n{extra}"),
            &format!("steps = {steps}\neval_every = 0\ncheckpoint_every = 1000"),
        )
    };
    let dir = tmp("init-from");
    let (first, _) = train_config(&dir.join("a"), &config("record_dataset = true", 300, 100));
    let from = format!("init_from = {:?}", first.display().to_string());
    let (second, summary) = train_config(&dir.join("b"), &config(&from, 50, 1000));
    assert_eq!(summary.step, 50);
    let load = |run: &Path| {
        subgoal::agents::registry::load_checkpoint(
            &run.join("checkpoint"),
            &burn::tensor::Device::flex(),
        )
        .unwrap()
    };
    let (a, b) = (load(&first), load(&second));
    assert_eq!(a.param_norms(), b.param_norms(), "the agent carried over");
    assert_eq!(a.steps(), b.steps());
    let obs = vec![0.01f32, -0.02, 0.03, 0.0];
    assert_eq!(
        a.act(&obs, None, true).unwrap(),
        b.act(&obs, None, true).unwrap()
    );

    // With updates, the buffer starts from the first run's recorded 300 transitions.
    let (third, _) = train_config(&dir.join("d"), &config(&from, 50, 10));
    let buffer: Vec<f64> = lines(&third)
        .iter()
        .filter(|l| l["kind"] == "train")
        .map(|l| l["buffer"].as_f64().unwrap())
        .collect();
    assert_eq!(
        buffer.last(),
        Some(&350.0),
        "300 recorded + 50 new: {buffer:?}"
    );

    // Another env's agent is refused, naming the mismatch.
    let wrong = format!("init_from = {:?}", first.display().to_string());
    let text = config(&wrong, 50, 1000).replace("inverted-pendulum", "reacher");
    std::fs::create_dir_all(dir.join("c")).unwrap();
    std::fs::write(dir.join("c/config.toml"), text).unwrap();
    let e = subgoal::train::train(&TrainOptions {
        config: Some(dir.join("c/config.toml")),
        out: dir.join("c/run"),
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap_err();
    assert!(e.to_string().contains("init_from"), "{e}");
}

#[test]
fn an_online_checkpoint_missing_its_recorded_in_flight_files_is_refused() {
    let _hdf5 = children::writing_hdf5();
    // A checkpoint records that it wrote learner.json and rollout.json (`online_files`): a
    // resume without one would depart from the unstopped run silently, so it is refused,
    // naming the file, and the run is left as it was.
    let config = tiny_td3(
        "inverted-pendulum",
        "warmup = 50",
        "steps = 200\nlog_every = 50\neval_every = 0\ncheckpoint_every = 100",
    );
    let dir = tmp("td3-online-files");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("config.toml"), &config).unwrap();
    let run = dir.join("run");
    let stopped = subgoal::train::train(&TrainOptions {
        config: Some(dir.join("config.toml")),
        out: run.clone(),
        stop_after: Some(100),
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap();
    assert_eq!(stopped.step, 100);
    let ckpt = run.join("checkpoint");
    assert!(
        subgoal::train::checkpoint::load_state(&ckpt)
            .unwrap()
            .online_files
    );
    assert!(subgoal::train::online::resumes_exactly(&ckpt));
    let snapshot = |r: &Path| -> Vec<(PathBuf, Vec<u8>)> {
        let mut files: Vec<(PathBuf, Vec<u8>)> = ["config.toml", "metrics.jsonl"]
            .iter()
            .map(|f| r.join(f))
            .chain(
                std::fs::read_dir(r.join("checkpoint"))
                    .unwrap()
                    .map(|e| e.unwrap().path()),
            )
            .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
            .collect();
        files.sort();
        files
    };
    for file in ["rollout.json", "learner.json"] {
        let path = ckpt.join(file);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert!(!subgoal::train::online::resumes_exactly(&ckpt), "{file}");
        let before = snapshot(&run);
        let e = try_resume(&run, None).unwrap_err().to_string();
        assert!(
            e.contains(&path.display().to_string())
                && e.contains("online_files")
                && e.contains(&format!("{file} is missing"))
                && e.contains("restore"),
            "{file}: {e}"
        );
        assert_eq!(snapshot(&run), before, "{file}: run changed");
        std::fs::write(&path, &bytes).unwrap();
    }
    assert_eq!(resume(&run, None).step, 200, "restored: resumes");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Two TD3 seeds (`TWO_SEEDS`) of a 400-step inverted-pendulum run (2 env copies, a
/// checkpoint every 200 steps) in `dir`, each trained alone into `alone[e]`: (dir, the
/// `--seeds` config file, alone, the `--seeds` folder to train them together).
fn two_seeds(tag: &str) -> (PathBuf, PathBuf, Vec<PathBuf>, PathBuf) {
    let dir = tmp(tag);
    std::fs::create_dir_all(&dir).unwrap();
    let config = |seed: u64| {
        tiny_td3(
            "inverted-pendulum",
            "warmup = 100\nenvs = 2",
            &format!(
                "steps = 400\nseed = {seed}\nlog_every = 100\neval_every = 200\ncheckpoint_every = 200"
            ),
        )
    };
    let file = dir.join("config.toml");
    std::fs::write(&file, config(0)).unwrap();
    let alone = TWO_SEEDS
        .iter()
        .map(|&s| train_config(&dir.join(format!("alone-{s}")), &config(s)).0)
        .collect();
    let out = dir.join("seeds");
    (dir, file, alone, out)
}

const TWO_SEEDS: [u64; 2] = [3, 5];

/// `train --seeds` of [`two_seeds`]' config into `out` (`--resume`: from their config.toml).
fn train_two_seeds(
    file: &Path,
    out: &Path,
    resume: bool,
    stop_after: Option<u64>,
) -> subgoal::error::Result<Vec<subgoal::train::TrainSummary>> {
    subgoal::train::members::train_seeds(
        &TrainOptions {
            config: (!resume).then(|| file.to_path_buf()),
            out: out.to_path_buf(),
            resume,
            stop_after,
            quiet: true,
            ..TrainOptions::default()
        },
        &TWO_SEEDS,
    )
}

/// `subgoal train --seeds` on an online experiment: one run per seed in `seed-<s>/`, each the
/// run that seed trains alone (history and checkpoint files, byte for byte on the CPU), and
/// `--resume` goes on with each member where it is: a stopped one from its checkpoint, a
/// finished one not at all, one that had not started from the beginning.
#[test]
fn online_seeds_train_one_run_per_seed_and_resume_each_where_it_is() {
    let _hdf5 = children::writing_hdf5();
    let (dir, file, alone, out) = two_seeds("online-seeds");
    let seeds = TWO_SEEDS;
    let train_seeds = |resume, stop_after| train_two_seeds(&file, &out, resume, stop_after);
    // Every member stops at step 200 (as if its time ran out there), then all resume.
    let stopped = train_seeds(false, Some(200)).unwrap();
    assert_eq!(
        stopped.iter().map(|s| s.step).collect::<Vec<_>>(),
        [200, 200]
    );
    let err = train_seeds(false, None).unwrap_err().to_string();
    assert!(
        err.contains("already has a checkpoint") && err.contains("--resume"),
        "{err}"
    );
    let resumed = train_seeds(true, None).unwrap();
    for (summary, (&seed, whole)) in resumed.iter().zip(seeds.iter().zip(&alone)) {
        assert_eq!((summary.start_step, summary.step), (200, 400));
        let run = out.join(format!("seed-{seed}"));
        assert_eq!(summary.run, run);
        let text = std::fs::read_to_string(run.join("config.toml")).unwrap();
        assert!(text.contains(&format!("seed = {seed}")), "{text}");
        assert_lockstep_members(&run, Some(2));
        assert_same_run(&run, whole, None);
    }
    // The folder's own plots: the mean over the members of every series they draw.
    let root = pngs(&out.join("plots"));
    assert!(!root.is_empty(), "no plots over the seeds");
    assert_eq!(root, pngs(&out.join("seed-3/plots")));
    assert!(out.join("plots/eval_return_mean.png").exists());
    // A member that had not started (its folder gone) trains from the start; the finished
    // one is done.
    std::fs::remove_dir_all(out.join("seed-5")).unwrap();
    let again = train_seeds(true, None).unwrap();
    assert_eq!(
        (again[0].start_step, again[0].step),
        (400, 400),
        "seed 3 is done"
    );
    assert_eq!(
        (again[1].start_step, again[1].step),
        (0, 400),
        "seed 5 starts"
    );
    assert_same_run(&out.join("seed-5"), &alone[1], None);
    // The folder reads as a --seeds run: every member evaluated, mean ± std over seeds.
    let report = subgoal::train::runner::eval_seeds(
        &out,
        subgoal::train::checkpoint::Saved::Last,
        Some(1),
        None,
    )
    .unwrap();
    let evaluated: Vec<u64> = report.members.iter().map(|(s, _)| *s).collect();
    assert_eq!(evaluated, seeds);
    let returns: Vec<f64> = report.members.iter().map(|(_, r)| r.return_mean).collect();
    let mean = returns.iter().sum::<f64>() / 2.0;
    assert!(
        (report.return_over_seeds.0 - mean).abs() < 1e-9,
        "{returns:?}"
    );
    // Side by side (`--jobs 2`): the same two runs.
    let side = dir.join("side");
    let both = subgoal::train::members::train_seeds(
        &TrainOptions {
            config: Some(file.clone()),
            out: side.clone(),
            online_members: subgoal::train::runner::OnlineMembers::Separate(2),
            quiet: true,
            ..TrainOptions::default()
        },
        &seeds,
    )
    .unwrap();
    assert_eq!(both.len(), 2);
    for (&seed, whole) in seeds.iter().zip(&alone) {
        let run = side.join(format!("seed-{seed}"));
        assert_lockstep_members(&run, None);
        assert_same_run(&run, whole, None);
    }
}

/// Ctrl-C during an online `--seeds --jobs 1` run (separate runs, one after another) stops
/// the member training (exit 130, a checkpoint of its step), starts no other, and names the
/// command that goes on, which resumes that member and starts the next.
#[test]
fn ctrl_c_stops_online_seeds_at_the_member_training_and_the_resume_goes_on() {
    let dir = tmp("ctrl-c-seeds");
    let out = dir.join("seeds");
    let first = out.join("seed-0");
    let (_, status, stderr) = interrupted_train(
        &dir,
        "warmup = 100",
        &out,
        &["--seeds", "0,1", "--jobs", "1"],
        &first,
    );
    let _hdf5 = children::writing_hdf5();
    assert_eq!(status.code(), Some(130), "{stderr}");
    assert!(
        stderr.contains(&format!(
            "subgoal train --out {} --seeds 0,1 --resume",
            out.display()
        )) && stderr.contains("seed-1 not started (0 of 2 members done)"),
        "{stderr}"
    );
    let stopped = subgoal::train::checkpoint::load_state(&first.join("checkpoint"))
        .unwrap()
        .step;
    assert!(stopped >= 300, "{stopped}");
    assert!(
        !out.join("seed-1").exists(),
        "the second seed did not start"
    );
    let resumed = subgoal::train::members::train_seeds(
        &TrainOptions {
            out: out.clone(),
            resume: true,
            steps: Some(stopped + 50),
            quiet: true,
            ..TrainOptions::default()
        },
        &[0, 1],
    )
    .unwrap();
    let steps: Vec<(u64, u64)> = resumed.iter().map(|s| (s.start_step, s.step)).collect();
    assert_eq!(steps, [(stopped, stopped + 50), (0, stopped + 50)]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Ctrl-C during a lockstep `--seeds` run (TD3's default: the members' agents one batched
/// model) stops every member at one step with its checkpoint, and the resume takes them on.
#[test]
fn ctrl_c_stops_every_lockstep_member_and_the_resume_goes_on() {
    let dir = tmp("ctrl-c-lockstep");
    let out = dir.join("seeds");
    let (_, status, stderr) = interrupted_train(
        &dir,
        "warmup = 100",
        &out,
        &["--seeds", "0,1"],
        &out.join("seed-0"),
    );
    let _hdf5 = children::writing_hdf5();
    assert_eq!(status.code(), Some(130), "{stderr}");
    assert!(
        stderr.contains("2 TD3 members train side by side as one batched model")
            // Each member's line, above the bars (also into this file, where they are hidden).
            && stderr.contains(&format!("[train] seed 1 (2 of 2): {}", out.join("seed-1").display()))
            && stderr.contains(&format!(
                "subgoal train --out {} --seeds 0,1 --resume",
                out.display()
            ))
            && stderr.contains("(0 of 2 members done)"),
        "{stderr}"
    );
    let stopped: Vec<u64> = [0, 1]
        .iter()
        .map(|s| {
            let ckpt = out.join(format!("seed-{s}/checkpoint"));
            subgoal::train::checkpoint::load_state(&ckpt).unwrap().step
        })
        .collect();
    // Both stop at one step (the members agree on the flag at each iteration's end), so the
    // resume trains them as one model again.
    assert!(stopped[0] >= 300 && stopped[0] == stopped[1], "{stopped:?}");
    let to = stopped[0] + 50;
    let resumed = subgoal::train::members::train_seeds(
        &TrainOptions {
            out: out.clone(),
            resume: true,
            steps: Some(to),
            quiet: true,
            ..TrainOptions::default()
        },
        &[0, 1],
    )
    .unwrap();
    let steps: Vec<(u64, u64)> = resumed.iter().map(|s| (s.start_step, s.step)).collect();
    assert_eq!(steps, [(stopped[0], to), (stopped[1], to)]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Lockstep members that stop at different steps, or resume from different ones, still
/// train exactly the runs their seeds train alone: one member done early leaves the model
/// and the other goes on in it; members at different steps train as separate runs.
#[test]
fn lockstep_members_stopping_early_or_resuming_apart_train_their_own_runs() {
    let _hdf5 = children::writing_hdf5();
    let (dir, file, alone, out) = two_seeds("lockstep-apart");
    let train_seeds =
        |resume, stop_after| train_two_seeds(&file, &out, resume, stop_after).unwrap();
    let set_steps = |seed: u64, steps: u64| {
        let path = out.join(format!("seed-{seed}/config.toml"));
        let text = std::fs::read_to_string(&path).unwrap();
        let edited: Vec<String> = text
            .lines()
            .map(|l| match l.starts_with("steps = ") {
                true => format!("steps = {steps}"),
                false => l.to_string(),
            })
            .collect();
        std::fs::write(&path, edited.join("\n")).unwrap();
    };
    let spans = |summaries: &[subgoal::train::TrainSummary]| -> Vec<(u64, u64)> {
        summaries.iter().map(|s| (s.start_step, s.step)).collect()
    };
    train_seeds(false, Some(200));
    // Seed 5 now ends at 300: it leaves the model there, seed 3 goes on in it to 400.
    set_steps(5, 300);
    assert_eq!(spans(&train_seeds(true, None)), [(200, 400), (200, 300)]);
    assert_same_run(&out.join("seed-3"), &alone[0], None);
    let upto = |run: &Path, last: u64| -> Vec<serde_json::Value> {
        let mut lines = history(run);
        lines.retain(|v| v["step"].as_u64().unwrap() <= last);
        lines
    };
    assert_eq!(upto(&out.join("seed-5"), 300), upto(&alone[1], 300));
    // Now seed 3 at 400 and seed 5 at 300 both go on, to 500 and 400: at different steps,
    // they train as separate runs, and seed 5's is still the one it trains alone.
    set_steps(3, 500);
    set_steps(5, 400);
    assert_eq!(spans(&train_seeds(true, None)), [(400, 500), (300, 400)]);
    assert_same_run(&out.join("seed-5"), &alone[1], None);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Asserts `timing.json`'s count of the members in `run`'s lockstep model (None: it trained
/// alone).
fn assert_lockstep_members(run: &Path, want: Option<u64>) {
    let text = std::fs::read_to_string(run.join("timing.json")).unwrap();
    let timing: serde_json::Value = serde_json::from_str(&text).unwrap();
    let got = timing["lockstep_members"].as_u64();
    assert_eq!(got, want, "{}: lockstep members", run.display());
}

/// HIRO `--seeds` members train in lockstep, each level one batched model (the high level
/// acting for the copies each member has due for a goal, which differ once the pendulum of
/// one member falls): every member's run is the one its seed trains alone, byte for byte on
/// the CPU, through a stop at step 300 and the resume. A warmup within a copy's first c
/// steps trains them as separate runs, the same runs again.
#[test]
fn hiro_seeds_train_in_lockstep_as_their_separate_runs() {
    let _hdf5 = children::writing_hdf5();
    let dir = tmp("hiro-seeds");
    std::fs::create_dir_all(&dir).unwrap();
    let config = |seed: u64, warmup: u64| {
        TINY_HIRO
            .replace("[train]\n", &format!("[train]\nseed = {seed}\n"))
            .replace("warmup = 200", &format!("warmup = {warmup}"))
    };
    let alone: Vec<PathBuf> = TWO_SEEDS
        .iter()
        .map(|&s| train_config(&dir.join(format!("alone-{s}")), &config(s, 200)).0)
        .collect();
    let file = dir.join("config.toml");
    std::fs::write(&file, config(0, 200)).unwrap();
    let out = dir.join("seeds");
    let spans = |summaries: &[subgoal::train::TrainSummary]| -> Vec<(u64, u64)> {
        summaries.iter().map(|s| (s.start_step, s.step)).collect()
    };
    let stopped = train_two_seeds(&file, &out, false, Some(300)).unwrap();
    assert_eq!(spans(&stopped), [(0, 300), (0, 300)]);
    let resumed = train_two_seeds(&file, &out, true, None).unwrap();
    assert_eq!(spans(&resumed), [(300, 600), (300, 600)]);
    for (&seed, whole) in TWO_SEEDS.iter().zip(&alone) {
        let run = out.join(format!("seed-{seed}"));
        assert_lockstep_members(&run, Some(2));
        assert_same_run(&run, whole, None);
    }
    // Warmup 10 ≤ (c − 1) × 2 envs: separate runs.
    let alone_short: Vec<PathBuf> = TWO_SEEDS
        .iter()
        .map(|&s| train_config(&dir.join(format!("short-{s}")), &config(s, 10)).0)
        .collect();
    std::fs::write(&file, config(0, 10)).unwrap();
    let short = dir.join("short-seeds");
    train_two_seeds(&file, &short, false, None).unwrap();
    for (&seed, whole) in TWO_SEEDS.iter().zip(&alone_short) {
        let run = short.join(format!("seed-{seed}"));
        assert_lockstep_members(&run, None);
        assert_same_run(&run, whole, None);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
