//! Reference parity: a fixed action sequence from a fixed state reproduces the observations,
//! rewards and termination flags recorded from the reference implementation (Gymnasium v4
//! for locomotion, D4RL semantics for the mazes) within 1e-5.
//! Fixtures: tests/fixtures/env/*.json, made by `python3 tools/record_fixtures.py`.

use serde::Deserialize;
use std::path::PathBuf;
use subgoal::env::{ENV_NAMES, make};

#[derive(Deserialize)]
struct Fixture {
    env: String,
    reference: String,
    qpos0: Vec<f64>,
    qvel0: Vec<f64>,
    goal: Option<Vec<f64>>,
    actions: Vec<Vec<f64>>,
    obs0: Vec<f64>,
    obs: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
}

const TOL: f64 = 1e-5;

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/env")
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= TOL * b.abs().max(1.0)
}

fn check(file: &str) {
    let path = fixture_dir().join(file);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let fx: Fixture =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    // Extra fixtures (`-wall`, `-goal`) are other rollouts of the same env.
    let name = fx.env.trim_end_matches("-wall").trim_end_matches("-goal");
    let mut env = make(name).unwrap();
    if let Some(goal) = &fx.goal {
        env.set_desired_goal(&[goal[0] as f32, goal[1] as f32])
            .unwrap();
    }
    env.reset_to_state(&fx.qpos0, &fx.qvel0).unwrap();
    let mut obs = vec![0.0f32; env.spec().obs_dim];
    env.observe(&mut obs);
    assert_eq!(obs.len(), fx.obs0.len(), "{file}: obs0 dim");
    for (i, (&a, &b)) in obs.iter().zip(&fx.obs0).enumerate() {
        assert!(close(a as f64, b), "{file}: obs0[{i}] = {a}, reference {b}");
    }
    assert!(!fx.actions.is_empty());
    for (t, action) in fx.actions.iter().enumerate() {
        let a: Vec<f32> = action.iter().map(|&x| x as f32).collect();
        let s = env.step(&a).unwrap();
        assert_eq!(s.obs.len(), fx.obs[t].len(), "{file}: obs dim");
        for (i, (&x, &y)) in s.obs.iter().zip(&fx.obs[t]).enumerate() {
            assert!(
                close(x as f64, y),
                "{file} ({}): step {t} obs[{i}] = {x}, reference {y}",
                fx.reference
            );
        }
        assert!(
            close(s.reward as f64, fx.rewards[t]),
            "{file}: step {t} reward {} vs {}",
            s.reward,
            fx.rewards[t]
        );
        assert_eq!(
            s.terminated, fx.terminated[t],
            "{file}: step {t} terminated"
        );
    }
}

#[test]
fn every_environment_has_a_fixture() {
    // ant-reacher has no reference to record: it is this project's task for D4RL's ant, whose
    // physics the antmaze fixtures check and `tests/antmaze_chain.rs` ties it to step by step.
    for name in ENV_NAMES.iter().filter(|&&n| n != "ant-reacher") {
        assert!(
            fixture_dir().join(format!("{name}.json")).is_file(),
            "missing fixture for {name}"
        );
    }
}

/// The goal logic of every maze is exercised: each `maze2d-*` / `antmaze-*` env has a replayed
/// fixture (`<name>.json` or `<name>-*.json`) whose sparse reward is 0 on some steps and
/// nonzero on others, and for antmaze (which terminates on success) that rollout ends with a
/// terminated step. (`hiro-antmaze` is left out: its reward, −distance, is dense and
/// nonzero on every step of its fixture, so any rollout checks it.)
#[test]
fn every_maze_has_a_goal_reaching_fixture() {
    let mut files: Vec<String> = std::fs::read_dir(fixture_dir())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|f| f.ends_with(".json"))
        .collect();
    files.sort();
    let mazes: Vec<&str> = ENV_NAMES
        .iter()
        .copied()
        .filter(|n| n.starts_with("maze2d") || n.starts_with("antmaze"))
        .collect();
    assert!(mazes.len() >= 6, "{mazes:?}");
    for name in mazes {
        let mine: Vec<&String> = files
            .iter()
            .filter(|f| *f == &format!("{name}.json") || f.starts_with(&format!("{name}-")))
            .collect();
        let reaching: Vec<&String> = mine
            .iter()
            .copied()
            .filter(|f| {
                let text = std::fs::read_to_string(fixture_dir().join(f)).unwrap();
                let fx: Fixture = serde_json::from_str(&text).unwrap();
                let hit = fx.rewards.iter().any(|&r| r != 0.0);
                let miss = fx.rewards.contains(&0.0);
                let ends = !name.starts_with("antmaze") || fx.terminated.last() == Some(&true);
                hit && miss && ends
            })
            .collect();
        assert!(
            !reaching.is_empty(),
            "{name}: none of its fixtures {mine:?} reaches the goal (a step with reward 0 and \
             one with a nonzero reward{}); add a `{name}-goal` rollout to \
             tools/record_fixtures.py",
            if name.starts_with("antmaze") {
                ", ending terminated"
            } else {
                ""
            }
        );
        for f in &reaching {
            assert!(
                PARITY_FILES.contains(&f.as_str()),
                "{f} reaches the goal but is not in the parity! list"
            );
        }
    }
}

macro_rules! parity {
    ($($test:ident => $file:literal),* $(,)?) => {
        $(#[test] fn $test() { check($file); })*
        /// Every fixture file replayed above.
        const PARITY_FILES: &[&str] = &[$($file),*];
    };
}

parity! {
    hopper => "hopper.json",
    walker2d => "walker2d.json",
    halfcheetah => "halfcheetah.json",
    ant => "ant.json",
    inverted_pendulum => "inverted-pendulum.json",
    reacher => "reacher.json",
    maze2d_umaze => "maze2d-umaze.json",
    maze2d_medium => "maze2d-medium.json",
    maze2d_large => "maze2d-large.json",
    antmaze_umaze => "antmaze-umaze.json",
    antmaze_medium => "antmaze-medium.json",
    antmaze_large => "antmaze-large.json",
    maze2d_umaze_wall => "maze2d-umaze-wall.json",
    antmaze_umaze_wall => "antmaze-umaze-wall.json",
    antmaze_umaze_goal => "antmaze-umaze-goal.json",
    maze2d_medium_goal => "maze2d-medium-goal.json",
    maze2d_large_goal => "maze2d-large-goal.json",
    antmaze_medium_goal => "antmaze-medium-goal.json",
    antmaze_large_goal => "antmaze-large-goal.json",
    hiro_antmaze => "hiro-antmaze.json",
}
