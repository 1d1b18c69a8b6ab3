//! antmaze end to end (issue 26): the goal-reaching ant (`ant-reacher`, goal-conditioned TD3
//! with hindsight goals), antmaze data collected with it in D4RL's layout, and HiGOC trained
//! and planning on that data. Plus the pieces the chain rests on: the controller's input is
//! the same wherever the ant stands and whichever way it faces, and hindsight relabeling
//! rewards the goals the episode really reached.

#[path = "common/scratch.rs"]
mod scratch;

use rand::SeedableRng;
use scratch::Scratch;
use subgoal::env::ant_reacher::{OBS_DIM, POLICY_INPUT_DIM, STATE_DIM, policy_input, reward};
use subgoal::env::make;
use subgoal::train::goal_reacher::{Reacher, hindsight_transitions};
use subgoal::train::{TrainOptions, train};

/// Rotates an ant state about the z axis by `psi` and moves it by `shift`: position, heading
/// quaternion and planar velocity turn; everything in the body frame stays.
fn moved(state: &[f32], psi: f32, shift: [f32; 2]) -> Vec<f32> {
    let mut s = state.to_vec();
    let (sn, c) = psi.sin_cos();
    let turn = |v: [f32; 2]| [c * v[0] - sn * v[1], sn * v[0] + c * v[1]];
    let p = turn([state[0], state[1]]);
    s[0] = p[0] + shift[0];
    s[1] = p[1] + shift[1];
    // q_z(psi) ⊗ q
    let (w, x, y, z) = (state[3], state[4], state[5], state[6]);
    let (hw, hz) = ((psi / 2.0).cos(), (psi / 2.0).sin());
    s[3] = hw * w - hz * z;
    s[4] = hw * x - hz * y;
    s[5] = hw * y + hz * x;
    s[6] = hw * z + hz * w;
    let v = turn([state[15], state[16]]);
    s[15] = v[0];
    s[16] = v[1];
    s
}

#[test]
fn the_controller_input_ignores_where_the_ant_stands_and_faces() {
    let mut env = make("ant-reacher").unwrap();
    let obs = env.reset(4);
    // A few steps, so velocities and joint angles are not the reset's.
    let mut obs = obs;
    for t in 0..5 {
        let a: Vec<f32> = (0..8).map(|i| ((t * 8 + i) as f32 * 0.7).sin()).collect();
        obs = env.step(&a).unwrap().obs;
    }
    assert_eq!(obs.len(), OBS_DIM);
    let (state, goal) = (&obs[..STATE_DIM], &obs[STATE_DIM..]);
    let mut base = vec![0.0; POLICY_INPUT_DIM];
    policy_input(state, goal, &mut base);
    for (psi, shift) in [(0.9f32, [12.0f32, -3.0f32]), (-2.5, [-20.0, 28.0])] {
        let s = moved(state, psi, shift);
        let g = {
            let (sn, c) = psi.sin_cos();
            [
                c * goal[0] - sn * goal[1] + shift[0],
                sn * goal[0] + c * goal[1] + shift[1],
            ]
        };
        let mut input = vec![0.0; POLICY_INPUT_DIM];
        policy_input(&s, &g, &mut input);
        for (i, (a, b)) in base.iter().zip(&input).enumerate() {
            assert!((a - b).abs() < 1e-3, "input {i}: {a} vs {b} (turned {psi})");
        }
    }
    // The goal part is the goal in the torso frame: a goal 2 m straight ahead of a torso
    // facing +y is (2, 0).
    let mut facing_y = state.to_vec();
    let half = std::f32::consts::FRAC_PI_4;
    facing_y[3..7].copy_from_slice(&[half.cos(), 0.0, 0.0, half.sin()]);
    let mut input = vec![0.0; POLICY_INPUT_DIM];
    policy_input(&facing_y, &[state[0], state[1] + 2.0], &mut input);
    assert!(
        (input[27] - 2.0).abs() < 1e-4 && input[28].abs() < 1e-4,
        "{:?}",
        &input[27..]
    );
}

#[test]
fn hindsight_goals_are_reached_states_and_their_rewards_follow_them() {
    // A straight walk along x at 0.1 m a step, goal far off at (0, 10).
    let row = |x: f32| {
        let mut o = vec![0.0f32; OBS_DIM];
        o[0] = x;
        o[2] = 0.6;
        o[3] = 1.0;
        o[STATE_DIM] = 0.0;
        o[STATE_DIM + 1] = 10.0;
        o
    };
    let episode: Vec<_> = (0..20)
        .map(|t| {
            (
                row(t as f32 * 0.1),
                vec![0.0f32; 8],
                row((t + 1) as f32 * 0.1),
            )
        })
        .collect();
    let mut rows = Vec::new();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(0);
    hindsight_transitions(&episode, 4, 0.1, &mut rng, &mut |i, _, r, n, m| {
        rows.push((i.to_vec(), r, n.to_vec(), m));
        Ok(())
    })
    .unwrap();
    assert_eq!(rows.len(), 20 * 5);
    let mut arrivals = 0;
    for (t, chunk) in rows.chunks(5).enumerate() {
        // The episode's own goal: moving along x barely changes the distance to (0, 10).
        let (_, r0, _, m0) = &chunk[0];
        assert!(r0.abs() < 0.25 && *m0 == 1.0, "t {t}: {r0}");
        for (input, r, next, mask) in &chunk[1..] {
            // Relabeled goals lie ahead on the x axis, at a state reached after t.
            let ahead = input[27];
            assert!(
                input[28].abs() < 1e-5 && ahead >= 0.1 - 1e-5,
                "t {t}: goal {ahead}"
            );
            // Walking towards it at 1 m/s, plus the bonus where the step arrives.
            let arrived = next[27] <= 0.5;
            let expect = 1.0 + if arrived { 10.0 } else { 0.0 };
            assert!(
                (r - expect).abs() < 1e-3,
                "t {t}: reward {r}, expected {expect}"
            );
            assert_eq!(*mask, if arrived { 0.0 } else { 1.0 });
            arrivals += arrived as usize;
        }
    }
    assert!(arrivals > 0, "some relabeled goals are reached");
    // The env's own reward is the same function.
    let (r, arrived) = reward(&[0.0, 0.0], &[0.0, 0.1], &[0.0, 0.5], 0.1);
    assert!((r - 11.0).abs() < 1e-4 && arrived);
}

/// A CI-sized run of the whole chain: a few hundred reacher steps, a small antmaze-umaze file
/// collected with that controller that reads back in D4RL's layout, a few HiGOC updates on it,
/// one planned episode.
#[test]
fn reacher_to_collected_antmaze_data_to_a_planned_episode() {
    use subgoal::data::collect::{AntmazeVariant, collect_antmaze};
    use subgoal::env::maze::MazeLayout;
    let dir = Scratch::new("antmaze-chain", "chain");
    let config = dir.join("reacher.toml");
    std::fs::write(
        &config,
        r#"
[env]
name = "ant-reacher"
[online]
algorithm = "goal_td3"
warmup = 150
buffer_size = 5000
[online.hindsight]
future_goals = 2
[online.td3]
actor = { hidden = [32, 32] }
critic = { hidden = [32, 32] }
[train]
steps = 300
batch_size = 32
log_every = 100
eval_every = 300
eval_episodes = 2
checkpoint_every = 300
"#,
    )
    .unwrap();
    let reacher_run = dir.join("reacher");
    train(&TrainOptions {
        config: Some(config),
        out: reacher_run.clone(),
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap();
    let metrics = std::fs::read_to_string(reacher_run.join("metrics.jsonl")).unwrap();
    assert!(metrics.contains("\"kind\":\"eval\""), "{metrics}");
    let device = subgoal::nn::device::ChosenDevice::cpu("test").device;
    let reacher = Reacher::load(&reacher_run, &device).unwrap();

    // Collect with it, as `subgoal collect --env antmaze-umaze --policy RUN` does.
    let mut act = |obs: &[f32], w: [f64; 2]| reacher.act(&obs[..29], &[w[0] as f32, w[1] as f32]);
    let ds = collect_antmaze(
        MazeLayout::UMaze,
        AntmazeVariant::FixedGoal,
        1200,
        0,
        &mut act,
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap();
    let data = dir.join("antmaze-umaze.hdf5");
    subgoal::data::d4rl::save(&data, &ds, "test").unwrap();
    let back = subgoal::data::d4rl::load(&data).unwrap();
    assert_eq!((back.len(), back.obs_dim(), back.act_dim()), (1200, 29, 8));
    let lens: Vec<usize> = back.episodes().iter().map(|e| e.len()).collect();
    assert_eq!(lens, [1001, 199]);
    assert_eq!(back.terminals(), ds.terminals());
    assert!(
        back.terminals()
            .iter()
            .zip(back.rewards())
            .all(|(&t, &r)| t == (r == 1.0))
    );
    let infos = back.infos();
    assert_eq!(infos.goal.as_ref().unwrap().dim(), 2);
    assert!(infos.qpos.is_some() && infos.qvel.is_some());
    // The controller moved the ant: its xy is not where it started.
    let (first, last) = (back.obs(0), back.obs(1000));
    assert!(
        ((first[0] - last[0]).powi(2) + (first[1] - last[1]).powi(2)).sqrt() > 0.05,
        "{first:?} → {last:?}"
    );

    // A few HiGOC updates on it and one planned episode (configs/antmaze/higoc_iql.toml cut
    // down).
    let higoc = dir.join("higoc.toml");
    std::fs::write(
        &higoc,
        format!(
            r#"
[env]
name = "antmaze-umaze"
[dataset]
path = "{}"
[agent]
kind = "iql"
[agent.config]
expectile = 0.9
beta = 3.0
actor = {{ hidden = [32, 32] }}
critic = {{ hidden = [32, 32] }}
value = {{ hidden = [32, 32] }}
[sampler]
kind = "goal"
[sampler.goal]
p_future = 1.0
reward = {{ kind = "sparse", epsilon = 0.5 }}
[cvae]
spacing = 50
epochs = 1
max_steps_per_epoch = 2
batch_size = 256
[train]
steps = 10
batch_size = 64
log_every = 10
eval_every = 0
eval_episodes = 1
[planner]
episodes = 1
methods = ["higoc"]
cem = {{ samples = 32, iterations = 2 }}
"#,
            data.display()
        ),
    )
    .unwrap();
    let run = dir.join("higoc");
    train(&TrainOptions {
        config: Some(higoc),
        out: run.clone(),
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap();
    let report = subgoal::higoc::plan_run(&subgoal::higoc::PlanOptions {
        run: run.clone(),
        plots: 0,
        quiet: true,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(report.rows.len(), 1);
    assert!(
        report.rows[0].plans_per_episode >= 14.0,
        "{:?}",
        report.rows[0]
    );
    // The report says which flat baseline its `flat` row is.
    let md = std::fs::read_to_string(run.join("report.md")).unwrap();
    assert!(
        md.contains(subgoal::higoc::report::FLAT_BASELINE_NOTE),
        "{md}"
    );
}

#[test]
fn collect_refuses_a_policy_that_is_not_goal_conditioned() {
    let dir = Scratch::new("antmaze-chain", "refuse");
    let config = dir.join("td3.toml");
    std::fs::write(
        &config,
        "[env]\nname = \"antmaze-umaze\"\n[online]\nalgorithm = \"td3\"\nwarmup = 20\n\
         [online.td3]\nactor = { hidden = [8] }\ncritic = { hidden = [8] }\n\
         [train]\nsteps = 40\nbatch_size = 8\neval_every = 40\neval_episodes = 1\ncheckpoint_every = 40\n",
    )
    .unwrap();
    let run = dir.join("td3");
    train(&TrainOptions {
        config: Some(config),
        out: run.clone(),
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap();
    let device = subgoal::nn::device::ChosenDevice::cpu("test").device;
    let err = Reacher::load(&run, &device)
        .err()
        .expect("a TD3 run is refused");
    match &err {
        subgoal::Error::Run { path, message, fix } => {
            assert_eq!(path, &run);
            assert!(message.contains("not goal-conditioned"), "{message}");
            assert!(fix.contains("ant_reacher.toml"), "{fix}");
        }
        other => panic!("expected a run error, got {other:?}"),
    }
    // A folder that is no run at all.
    assert!(matches!(
        Reacher::load(&dir, &device),
        Err(subgoal::Error::Run { .. })
    ));
    // An env with another goal layout cannot train goal_td3.
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "[env]\nname = \"antmaze-umaze\"\n[online]\nalgorithm = \"goal_td3\"\nwarmup = 5\n[train]\nsteps = 10\n",
    )
    .unwrap();
    let err = train(&TrainOptions {
        config: Some(bad),
        out: dir.join("bad"),
        quiet: true,
        ..TrainOptions::default()
    })
    .err()
    .expect("goal_td3 on antmaze-umaze is refused");
    assert!(err.to_string().contains("ant-reacher"), "{err}");
}

/// The released controller (`models/ant-reacher`, what `subgoal collect` makes antmaze data
/// with) still walks to waypoints and through the umaze: the bars of `subgoal reacher` on a
/// CI-sized sample (its full figures are in models/README.md).
#[test]
fn the_released_reacher_reaches_waypoints_and_the_umaze_goal() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let device = subgoal::nn::device::ChosenDevice::cpu("test").device;
    let reacher = Reacher::load(&root.join("models/ant-reacher"), &device).unwrap();
    let report = subgoal::train::goal_reacher::reacher_report(&reacher, 40, 6, 7).unwrap();
    assert!(report.waypoint_success >= 0.85, "{}", report.render());
    assert!(report.maze_success >= 4.0 / 6.0, "{}", report.render());
}

/// ant-reacher's physics are antmaze's (the parity-tested D4RL ant): from the same state, the
/// same actions give the same states, bit for bit, while no wall is touched.
#[test]
fn the_reacher_ant_moves_as_the_antmaze_ant() {
    let mut reacher = make("ant-reacher").unwrap();
    let mut maze = make("antmaze-umaze").unwrap();
    maze.reset(3);
    let (q, v) = (maze.qpos().to_vec(), maze.qvel().to_vec());
    reacher.reset(3);
    reacher.reset_to_state(&q, &v).unwrap();
    maze.reset_to_state(&q, &v).unwrap();
    for t in 0..30 {
        let a: Vec<f32> = (0..8).map(|i| ((t * 8 + i) as f32 * 1.3).sin()).collect();
        let (r, m) = (reacher.step(&a).unwrap(), maze.step(&a).unwrap());
        assert_eq!(&r.obs[..STATE_DIM], &m.obs[..], "step {t}");
        assert_eq!(reacher.qpos(), maze.qpos(), "step {t}");
    }
}

/// `upside_down` on hand-worked orientations: upright and tilted 60° are not, turned π about
/// x is (the torso's up axis points down).
#[test]
fn upside_down_reads_the_torso_orientation() {
    use subgoal::env::ant_reacher::upside_down;
    let mut upright = [0.0f32; 29];
    upright[2] = 0.55;
    upright[3] = 1.0; // identity quaternion (w, x, y, z)
    let mut flipped = upright;
    flipped[3] = 0.0;
    flipped[4] = 1.0;
    let mut tilted = upright;
    tilted[3] = (std::f32::consts::PI / 6.0).cos();
    tilted[5] = (std::f32::consts::PI / 6.0).sin();
    assert!(!upside_down(&upright) && !upside_down(&tilted) && upside_down(&flipped));
    // Unnormalised quaternions (D4RL's reset leaves them so) read the same.
    let mut scaled = flipped;
    scaled[4] = 2.0;
    assert!(upside_down(&scaled));
}
