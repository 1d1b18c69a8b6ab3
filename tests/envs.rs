//! Env API behaviour: dims, termination and truncation rules, determinism, bad input, maze
//! walls, success radius and evaluation goals.

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use subgoal::Error;
use subgoal::env::maze::{MazeFrame, MazeLayout};
use subgoal::env::vector::VecEnv;
use subgoal::env::{ENV_NAMES, Env, canonical_name, make};

fn random_action(env: &dyn Env, rng: &mut SmallRng) -> Vec<f32> {
    let s = env.spec();
    (0..s.act_dim)
        .map(|i| rng.random_range(s.action_low[i]..=s.action_high[i]))
        .collect()
}

#[test]
fn every_env_resets_and_steps_with_its_dims() {
    let expected = [
        ("hopper", 11, 3),
        ("walker2d", 17, 6),
        ("halfcheetah", 17, 6),
        ("ant", 27, 8),
        ("inverted-pendulum", 4, 1),
        ("reacher", 11, 2),
        ("maze2d-umaze", 4, 2),
        ("maze2d-medium", 4, 2),
        ("maze2d-large", 4, 2),
        ("antmaze-umaze", 29, 8),
        ("antmaze-medium", 29, 8),
        ("antmaze-large", 29, 8),
        ("hiro-antmaze", 29, 8),
        ("ant-reacher", 31, 8),
    ];
    assert_eq!(expected.len(), ENV_NAMES.len());
    let mut rng = SmallRng::seed_from_u64(3);
    for (name, obs_dim, act_dim) in expected {
        let mut env = make(name).unwrap();
        assert_eq!(env.spec().obs_dim, obs_dim, "{name} obs dim");
        assert_eq!(env.spec().act_dim, act_dim, "{name} act dim");
        let obs = env.reset(1);
        assert_eq!(obs.len(), obs_dim);
        assert!(obs.iter().all(|x| x.is_finite()));
        for _ in 0..5 {
            let a = random_action(env.as_ref(), &mut rng);
            let s = env.step(&a).unwrap();
            assert_eq!(s.obs.len(), obs_dim, "{name}");
            assert!(
                s.obs.iter().all(|x| x.is_finite()) && s.reward.is_finite(),
                "{name}"
            );
        }
        assert_eq!(env.elapsed_steps(), 5);
        assert_eq!(
            env.spec().goal.is_some(),
            name.contains("maze") || name == "ant-reacher",
            "{name} goal space"
        );
    }
}

#[test]
fn reset_is_deterministic_under_a_seed() {
    for &name in ENV_NAMES {
        let mut a = make(name).unwrap();
        let mut b = make(name).unwrap();
        let (oa, ob) = (a.reset(7), b.reset(7));
        assert_eq!(oa, ob, "{name}: same seed, same first obs");
        assert_ne!(oa, a.reset(8), "{name}: another seed, another start");
        a.reset(7);
        let mut rng = SmallRng::seed_from_u64(0);
        for _ in 0..20 {
            let act = random_action(a.as_ref(), &mut rng);
            assert_eq!(
                a.step(&act).unwrap().obs,
                b.step(&act).unwrap().obs,
                "{name}"
            );
        }
    }
}

#[test]
fn hopper_terminates_when_it_falls_and_halfcheetah_never_does() {
    let mut env = make("hopper").unwrap();
    env.reset(0);
    let (mut q, v) = (env.qpos().to_vec(), env.qvel().to_vec());
    q[1] = 0.5; // torso height below the healthy 0.7
    env.set_state(&q, &v).unwrap();
    assert!(env.step(&[0.0; 3]).unwrap().terminated);

    env.reset(0);
    assert!(
        !env.step(&[0.0; 3]).unwrap().terminated,
        "upright hopper is healthy"
    );

    let mut cheetah = make("halfcheetah").unwrap();
    cheetah.reset(0);
    let (mut q, v) = (cheetah.qpos().to_vec(), cheetah.qvel().to_vec());
    q[1] = -3.0; // even buried and flipped
    q[2] = 3.0;
    cheetah.set_state(&q, &v).unwrap();
    assert!(!cheetah.step(&[0.0; 6]).unwrap().terminated);
}

#[test]
fn inverted_pendulum_terminates_past_0_2_rad() {
    let mut env = make("inverted-pendulum").unwrap();
    env.reset(0);
    env.set_state(&[0.0, 0.25], &[0.0, 0.0]).unwrap();
    assert!(env.step(&[0.0]).unwrap().terminated);
    env.set_state(&[0.0, 0.0], &[0.0, 0.0]).unwrap();
    assert!(!env.step(&[0.0]).unwrap().terminated);
}

#[test]
fn truncation_at_max_episode_steps() {
    let mut env = make("reacher").unwrap();
    env.reset(0);
    for t in 1..=50 {
        let s = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!(
            s.truncated,
            t == 50,
            "reacher truncates at step 50 only (t = {t})"
        );
        assert!(!s.terminated);
    }
    assert_eq!(make("maze2d-umaze").unwrap().spec().max_episode_steps, 300);
    assert_eq!(make("maze2d-large").unwrap().spec().max_episode_steps, 800);
    assert_eq!(make("antmaze-umaze").unwrap().spec().max_episode_steps, 700);
    assert_eq!(
        make("antmaze-medium").unwrap().spec().max_episode_steps,
        1000
    );
    assert_eq!(make("hopper").unwrap().spec().max_episode_steps, 1000);
}

#[test]
fn bad_actions_are_errors_not_clips() {
    let mut env = make("hopper").unwrap();
    env.reset(0);
    match env.step(&[0.0, 0.0]) {
        Err(Error::ActionDim {
            expected: 3,
            got: 2,
            ..
        }) => {}
        other => panic!("expected ActionDim, got {other:?}"),
    }
    match env.step(&[0.0, f32::NAN, 0.0]) {
        Err(Error::NonFiniteAction { index: 1, .. }) => {}
        other => panic!("expected NonFiniteAction, got {other:?}"),
    }
    let mut maze = make("maze2d-umaze").unwrap();
    maze.reset(0);
    assert!(matches!(
        maze.step(&[f32::INFINITY, 0.0]),
        Err(Error::NonFiniteAction { index: 0, .. })
    ));
    assert_eq!(
        env.elapsed_steps(),
        0,
        "rejected actions do not advance the env"
    );
}

#[test]
fn unknown_env_lists_the_known_ones() {
    let err = make("hoppr").err().expect("unknown env must fail");
    let msg = err.to_string();
    assert!(msg.contains("hoppr"), "{msg}");
    for name in ENV_NAMES {
        assert!(msg.contains(name), "message lists {name}: {msg}");
    }
    assert_eq!(
        canonical_name("antmaze-medium-diverse-v2"),
        Some("antmaze-medium")
    );
    assert_eq!(canonical_name("maze2d-large-v1"), Some("maze2d-large"));
    assert_eq!(canonical_name("Hopper-v4"), Some("hopper"));
}

#[test]
fn maze2d_walls_stop_the_point_mass() {
    // U-maze cell (1, 1) is free, (0, 1) above it is a wall spanning qpos x in [-0.7, 0.3].
    let mut env = make("maze2d-umaze").unwrap();
    env.reset(0);
    env.set_state(&[0.8, 0.8], &[0.0, 0.0]).unwrap();
    let mut min_x = f64::MAX;
    for _ in 0..300 {
        env.step(&[-1.0, 0.0]).unwrap();
        min_x = min_x.min(env.qpos()[0]);
    }
    // Sphere radius 0.1: the centre stays at the wall face + radius, up to soft-contact depth.
    assert!(
        min_x > 0.3 + 0.05,
        "point mass went into the wall: x = {min_x}"
    );
    assert!(
        min_x < 0.45,
        "point mass should be pressed against the wall: x = {min_x}"
    );
    // Without a wall the same push moves it far: open corridor along +y in row 1.
    env.set_state(&[0.8, 0.8], &[0.0, 0.0]).unwrap();
    for _ in 0..100 {
        env.step(&[0.0, 1.0]).unwrap();
    }
    assert!(env.qpos()[1] > 2.0, "free corridor: y = {}", env.qpos()[1]);
}

#[test]
fn antmaze_walls_stop_the_ant() {
    // The ant starts at the origin (cell (1, 1)); cell (1, 0) to its -x side is a wall whose
    // face is at x = -2. Launch the ant at it.
    let mut env = make("antmaze-umaze").unwrap();
    env.reset(0);
    let (q, mut v) = (env.qpos().to_vec(), env.qvel().to_vec());
    v[0] = -6.0;
    env.set_state(&q, &v).unwrap();
    let mut min_x = f64::MAX;
    for _ in 0..60 {
        env.step(&[0.0; 8]).unwrap();
        min_x = min_x.min(env.qpos()[0]);
    }
    assert!(min_x > -2.0, "ant torso passed the wall face: x = {min_x}");
    assert!(
        min_x < -1.0,
        "ant should have reached the wall: x = {min_x}"
    );
}

#[test]
fn success_fires_within_half_a_unit() {
    let mut env = make("maze2d-medium").unwrap();
    env.reset(0);
    let goal: Vec<f64> = env
        .desired_goal()
        .unwrap()
        .iter()
        .map(|&g| g as f64)
        .collect();
    assert_eq!(goal, vec![6.0, 6.0]);
    for (dx, hit) in [
        (0.49, true),
        (0.3, true),
        (0.0, true),
        (0.51, false),
        (1.0, false),
    ] {
        env.set_state(&[goal[0] - dx, goal[1]], &[0.0, 0.0])
            .unwrap();
        let s = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!(s.info.success, Some(hit), "maze2d offset {dx}");
        assert_eq!(s.reward, if hit { 1.0 } else { 0.0 });
        assert!(!s.terminated, "maze2d never terminates");
    }
    let spec = env.spec().goal.clone().unwrap();
    assert!(spec.is_success(&[0.5, 0.0], &[0.0, 0.0]));
    assert!(!spec.is_success(&[0.5001, 0.0], &[0.0, 0.0]));

    let mut ant = make("antmaze-umaze").unwrap();
    ant.reset(0);
    ant.set_desired_goal(&[0.0, 8.0]).unwrap();
    for (dy, hit) in [(0.2, true), (1.0, false)] {
        let (mut q, v) = (ant.qpos().to_vec(), vec![0.0; ant.qvel().len()]);
        q[0] = 0.0;
        q[1] = 8.0 - dy;
        ant.set_state(&q, &v).unwrap();
        let s = ant.step(&[0.0; 8]).unwrap();
        assert_eq!(s.info.success, Some(hit), "antmaze offset {dy}");
        assert_eq!(s.terminated, hit, "antmaze eval episodes end on success");
    }
    // D4RL's antmaze radius, 0.5, at its edge.
    let spec = ant.spec().goal.clone().unwrap();
    assert!(spec.is_success(&[0.0, 8.49], &[0.0, 8.0]));
    assert!(spec.is_success(&[0.0, 8.5], &[0.0, 8.0]));
    assert!(!spec.is_success(&[0.0, 8.51], &[0.0, 8.0]));
}

#[test]
fn eval_goals_land_in_the_goal_cell() {
    let mut rng = SmallRng::seed_from_u64(11);
    for layout in [MazeLayout::UMaze, MazeLayout::Medium, MazeLayout::Large] {
        let env = make(&format!("antmaze-{}", layout.name())).unwrap();
        let grid = layout.grid();
        for _ in 0..500 {
            let g = env.sample_eval_goal(&mut rng).unwrap();
            let cell = MazeFrame::ANTMAZE.cell_of(&grid, [g[0] as f64, g[1] as f64]);
            assert_eq!(
                cell,
                Some(layout.antmaze_goal_cell()),
                "{layout:?} goal {g:?}"
            );
        }
        let maze2d = make(&format!("maze2d-{}", layout.name())).unwrap();
        let g = maze2d.sample_eval_goal(&mut rng).unwrap();
        let (r, c) = layout.maze2d_goal_cell();
        assert_eq!(g, vec![r as f32, c as f32]);
    }
    // Goal centres from the reference: umaze (0, 8), medium (20, 20), large (32, 24).
    assert_eq!(
        MazeFrame::ANTMAZE.cell_center(MazeLayout::UMaze.antmaze_goal_cell()),
        [0.0, 8.0]
    );
    assert_eq!(
        MazeFrame::ANTMAZE.cell_center(MazeLayout::Medium.antmaze_goal_cell()),
        [20.0, 20.0]
    );
    assert_eq!(
        MazeFrame::ANTMAZE.cell_center(MazeLayout::Large.antmaze_goal_cell()),
        [32.0, 24.0]
    );
}

#[test]
fn vectorised_runner_is_deterministic_whatever_the_thread_count() {
    let run = |threads: usize| {
        let mut v = VecEnv::new("hopper", 6, threads, 42).unwrap();
        let mut rng = SmallRng::seed_from_u64(5);
        let mut trace = Vec::new();
        for _ in 0..150 {
            let actions: Vec<f32> = (0..6 * 3).map(|_| rng.random_range(-1.0..=1.0)).collect();
            v.step(&actions).unwrap();
            trace.extend_from_slice(&v.obs);
            trace.extend(v.outcomes.iter().map(|o| o.reward));
        }
        trace
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
    // Copies differ from each other (per-copy seeds), and episodes did end and reset.
    let mut v = VecEnv::new("hopper", 2, 2, 42).unwrap();
    assert_ne!(v.obs[..11], v.obs[11..]);
    let mut ended = 0;
    for _ in 0..400 {
        v.step(&[1.0; 6]).unwrap();
        ended += (0..2).filter(|&i| v.done(i)).count();
    }
    assert!(ended > 0, "full-torque hopper falls and auto-resets");
    assert!(matches!(v.step(&[0.0; 5]), Err(Error::VecEnv(_))));
}

#[test]
fn missing_model_files_say_how_to_get_them() {
    // A child process, so this test's environment change cannot race the others.
    let exe = env!("CARGO_BIN_EXE_subgoal");
    let out = std::process::Command::new(exe)
        .arg("envs")
        .env("SUBGOAL_ASSETS", "/nonexistent/subgoal-assets")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/nonexistent/subgoal-assets/hopper.xml"),
        "{err}"
    );
    assert!(err.contains("tools/setup"), "{err}");
}

#[test]
fn mujoco_warnings_go_to_stderr_once_and_write_no_log_file() {
    // halfcheetah's Gymnasium XML uses a deprecated attribute, so loading it warns; MuJoCo's
    // default handler would append that to MUJOCO_LOG.TXT in the working folder.
    let dir = std::env::temp_dir().join(format!("subgoal-mjlog-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"))
        .arg("envs")
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.matches("MuJoCo warning").count() <= 1, "{err}");
    assert!(!dir.join("MUJOCO_LOG.TXT").exists(), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Steps `env` with `actions`, returning every observation's bits, reward and ending.
fn trace(env: &mut dyn Env, actions: &[Vec<f32>]) -> Vec<(Vec<u32>, u32, bool, bool)> {
    actions
        .iter()
        .map(|a| {
            let s = env.step(a).unwrap();
            let bits = s.obs.iter().map(|x| x.to_bits()).collect();
            (bits, s.reward.to_bits(), s.terminated, s.truncated)
        })
        .collect()
}

#[test]
fn a_saved_env_state_continues_bit_for_bit_in_another_copy() {
    // Mid-episode, with the solver warm-started and the bodies moving: a fresh copy given the
    // saved state takes the very steps the original takes (observations, rewards, endings,
    // the step counter's time limit). Ant's and reacher's rewards read body positions from
    // before the step, which a state of qpos and qvel alone would get wrong.
    let mut rng = SmallRng::seed_from_u64(8);
    for &name in ENV_NAMES {
        let mut env = make(name).unwrap();
        env.reset(21);
        let max = env.spec().max_episode_steps;
        let before = 25.min(max - 10);
        for _ in 0..before {
            let a = random_action(env.as_ref(), &mut rng);
            if env.step(&a).unwrap().terminated {
                env.reset(22);
            }
        }
        let saved = env.save_state();
        assert_eq!(saved.elapsed, env.elapsed_steps(), "{name}");
        let mut copy = make(name).unwrap();
        copy.reset(99);
        copy.restore_state(&saved).unwrap();
        assert_eq!(copy.save_state(), saved, "{name}: restored as saved");
        // Up to the time limit where it is near (reacher, inverted pendulum); a copy that
        // terminates early ends the comparison at the same step in both.
        let actions: Vec<Vec<f32>> = (0..(max - env.elapsed_steps()).min(60))
            .map(|_| random_action(env.as_ref(), &mut rng))
            .collect();
        let (ours, theirs) = (
            trace(env.as_mut(), &actions),
            trace(copy.as_mut(), &actions),
        );
        let end = ours
            .iter()
            .position(|s| s.2)
            .map_or(actions.len(), |i| i + 1);
        assert_eq!(ours[..end], theirs[..end], "{name}");
        assert_eq!(env.desired_goal(), copy.desired_goal(), "{name}");
    }
    // Another env's state is refused, naming what does not fit.
    let hopper = make("hopper").unwrap().save_state();
    let e = make("walker2d")
        .unwrap()
        .restore_state(&hopper)
        .unwrap_err()
        .to_string();
    assert!(e.contains("physics state") && e.contains("walker2d"), "{e}");
}

#[test]
fn a_saved_runner_continues_its_episodes_and_resets() {
    // Three pendulum copies through several auto-resets: a runner restored from the saved
    // state (same seed) steps exactly as the original, resets included (each copy's episode
    // index is part of the state).
    let mut rng = SmallRng::seed_from_u64(4);
    let mut venv = VecEnv::new("inverted-pendulum", 3, 2, 5).unwrap();
    let act = |rng: &mut SmallRng| {
        (0..3)
            .map(|_| rng.random_range(-3.0..=3.0))
            .collect::<Vec<f32>>()
    };
    for _ in 0..37 {
        venv.step(&act(&mut rng)).unwrap();
    }
    let saved = venv.save_state();
    assert!(
        saved.episodes.iter().any(|&k| k > 0),
        "{:?}",
        saved.episodes
    );
    let mut back = VecEnv::new("inverted-pendulum", 3, 1, 5).unwrap();
    back.restore_state(&saved).unwrap();
    assert_eq!(back.obs, venv.obs);
    let mut resets = 0;
    for _ in 0..80 {
        let a = act(&mut rng);
        venv.step(&a).unwrap();
        back.step(&a).unwrap();
        assert_eq!(back.obs, venv.obs);
        assert_eq!(back.outcomes, venv.outcomes);
        resets += (0..3).filter(|&i| venv.done(i)).count();
    }
    assert!(resets >= 3, "the comparison crosses resets: {resets}");
    // Another number of copies is refused.
    let mut two = VecEnv::new("inverted-pendulum", 2, 1, 5).unwrap();
    let e = two.restore_state(&saved).unwrap_err().to_string();
    assert!(e.contains("3 env copies") && e.contains("2 copies"), "{e}");
}
