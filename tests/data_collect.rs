//! `subgoal collect`: maze2d by D4RL's procedure replays in the env to the same states; the
//! waypoint controller reaches its targets; locomotion rollouts carry D4RL's flags.

use indicatif::ProgressBar;
use subgoal::data::collect::{MazeWaypointController, collect_maze2d, collect_rollouts};
use subgoal::data::d4rl;
use subgoal::env::make;
use subgoal::env::maze::MazeLayout;

#[test]
fn maze2d_data_replays_in_the_env_to_the_same_states() {
    let ds = collect_maze2d(
        MazeLayout::Medium,
        3000,
        4,
        Some(0.5),
        &ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(ds.len(), 3000);
    let (qpos, qvel) = (
        ds.infos().qpos.as_ref().unwrap(),
        ds.infos().qvel.as_ref().unwrap(),
    );
    let mut env = make("maze2d-medium").unwrap();
    let f64s = |r: &[f32]| r.iter().map(|&x| x as f64).collect::<Vec<_>>();
    // Row by row: from the recorded state, the recorded action gives the next recorded state.
    for t in 0..ds.len() - 1 {
        assert_eq!(
            &ds.obs(t)[..2],
            qpos.row(t),
            "row {t}: observation is the recorded qpos"
        );
        env.reset_to_state(&f64s(qpos.row(t)), &f64s(qvel.row(t)))
            .unwrap();
        env.step(ds.action(t)).unwrap();
        for (i, (&a, &b)) in env
            .qpos()
            .iter()
            .chain(env.qvel())
            .zip(qpos.row(t + 1).iter().chain(qvel.row(t + 1)))
            .enumerate()
        {
            assert!(
                (a - b as f64).abs() <= 1e-4 * (b.abs() as f64).max(1.0),
                "row {t} -> {}: state[{i}] {a} vs {b}",
                t + 1
            );
        }
    }
    // One continuous trajectory: no terminals; open-loop replay of the first 300 rows tracks.
    assert!(ds.terminals().iter().all(|&t| !t));
    env.reset_to_state(&f64s(qpos.row(0)), &f64s(qvel.row(0)))
        .unwrap();
    for t in 0..300 {
        let d = (env.qpos()[0] - qpos.row(t)[0] as f64)
            .abs()
            .max((env.qpos()[1] - qpos.row(t)[1] as f64).abs());
        assert!(d < 1e-3, "open-loop replay drifted by {d} at row {t}");
        env.step(ds.action(t)).unwrap();
    }
}

#[test]
fn maze2d_collection_reaches_targets_and_relabels_rewards() {
    let ds = collect_maze2d(MazeLayout::UMaze, 5000, 1, None, &ProgressBar::hidden()).unwrap();
    let goals = ds.infos().goal.as_ref().unwrap();
    let switches = ds.timeouts().iter().filter(|&&t| t).count();
    assert!(
        switches >= 20,
        "the controller should solve many targets in 5000 steps, got {switches}"
    );
    // Most switches are solved targets, not the 300-step budget: check the state is near the
    // commanded goal at the switch.
    let solved = (0..ds.len())
        .filter(|&t| ds.timeouts()[t])
        .filter(|&t| {
            let (o, g) = (ds.obs(t), goals.row(t));
            ((o[0] - g[0].round()).powi(2) + (o[1] - g[1].round()).powi(2)).sqrt() < 0.1
        })
        .count();
    assert!(
        solved as f64 >= 0.9 * switches as f64,
        "{solved} of {switches} switches at the target"
    );
    // Reward: 1 iff the current observation is within 0.5 of the eval target (1, 1).
    for t in 0..ds.len() {
        let o = ds.obs(t);
        let near = ((o[0] as f64 - 1.0).powi(2) + (o[1] as f64 - 1.0).powi(2)).sqrt() <= 0.5;
        assert_eq!(ds.rewards()[t], if near { 1.0 } else { 0.0 }, "row {t}");
    }
    assert!(
        ds.rewards().contains(&1.0),
        "the trajectory visits the eval target"
    );
    // Deterministic under a seed.
    let again = collect_maze2d(MazeLayout::UMaze, 5000, 1, None, &ProgressBar::hidden()).unwrap();
    assert_eq!(ds.observations(), again.observations());
}

#[test]
fn waypoints_follow_the_corridors() {
    let mut c = MazeWaypointController::new(MazeLayout::UMaze.grid());
    let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(0);
    c.action([3.0, 1.0], [0.0, 0.0], [1.0, 1.0], &mut rng);
    let cells: Vec<(i64, i64)> = c
        .waypoints()
        .iter()
        .map(|w| (w[0].ceil() as i64, w[1].ceil() as i64))
        .collect();
    // Around the U: (3,1) → (3,2) → (3,3) → (2,3) → (1,3) → (1,2) → (1,1).
    assert_eq!(cells, vec![(3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]);
    assert_eq!(
        *c.waypoints().last().unwrap(),
        [1.0, 1.0],
        "the final waypoint is the exact target cell"
    );
}

#[test]
fn locomotion_rollouts_carry_d4rl_flags_and_round_trip() {
    let ds = collect_rollouts("hopper", 600, 2, None, None, &ProgressBar::hidden()).unwrap();
    assert!(ds.terminals().iter().any(|&t| t), "random hopper falls");
    let next = ds.next_observations().unwrap();
    for e in ds.episodes() {
        for t in e.start..e.end - 1 {
            assert_eq!(
                next.row(t),
                ds.obs(t + 1),
                "next_obs inside an episode is the next row"
            );
        }
    }
    assert!(
        ds.timeouts()[599] || ds.terminals()[599],
        "the last row closes its episode"
    );
    let dir = std::env::temp_dir().join(format!("subgoal-collect-{}", std::process::id()));
    let path = dir.join("hopper-random.hdf5");
    d4rl::save(&path, &ds, "test").unwrap();
    let back = d4rl::load(&path).unwrap();
    assert_eq!(back.observations(), ds.observations());
    assert_eq!(back.terminals(), ds.terminals());
    assert_eq!(back.infos().qpos, ds.infos().qpos);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn antmaze_writer_drives_any_policy_through_bfs_waypoints() {
    use subgoal::data::collect::{AntmazeVariant, collect_antmaze};
    use subgoal::env::maze::MazeFrame;
    let grid = MazeLayout::UMaze.grid();
    for variant in [
        AntmazeVariant::FixedGoal,
        AntmazeVariant::Diverse,
        AntmazeVariant::Play,
    ] {
        let mut seen_waypoints = Vec::new();
        // A stand-in for a trained goal-reaching ant: it records the waypoint it is given.
        let mut policy = |obs: &[f32], waypoint: [f64; 2]| {
            assert_eq!(obs.len(), 29);
            seen_waypoints.push(waypoint);
            Ok(vec![0.0f32; 8])
        };
        let ds = collect_antmaze(
            MazeLayout::UMaze,
            variant,
            2100,
            3,
            &mut policy,
            &ProgressBar::hidden(),
        )
        .unwrap();
        assert_eq!(ds.len(), 2100);
        // 1001-step episodes, each closed by a timeout. (A reached goal sets `terminals` as
        // antmaze-v2 does, which the episode view also splits at; the collector's episodes
        // are the timeout segments.)
        let ends: Vec<usize> = (0..ds.len()).filter(|&t| ds.timeouts()[t]).collect();
        assert_eq!(
            ends,
            vec![1000, 2001, 2099],
            "{variant:?}: 1001-step episodes"
        );
        assert!(
            ds.terminals()
                .iter()
                .zip(ds.rewards())
                .all(|(&t, &r)| t == (r == 1.0)),
            "{variant:?}: terminals mark the rewarded rows"
        );
        if variant == AntmazeVariant::FixedGoal {
            // A motionless ant at the start never reaches the evaluation target.
            assert!(ds.rewards().iter().all(|&r| r == 0.0));
        }
        let goals = ds.infos().goal.as_ref().unwrap();
        for (start, end) in [(0, 1001), (1001, 2002), (2002, 2100)] {
            let g = goals.row(start);
            let cell = MazeFrame::ANTMAZE
                .cell_of(&grid, [g[0] as f64, g[1] as f64])
                .unwrap();
            assert!(
                !grid.is_wall(cell.0, cell.1),
                "{variant:?}: goal {g:?} in a free cell"
            );
            if variant == AntmazeVariant::FixedGoal {
                assert_eq!(
                    cell,
                    (3, 1),
                    "fixed-goal data always commands the eval goal cell"
                );
                assert!(
                    ds.obs(start)[0].abs() < 0.2 && ds.obs(start)[1].abs() < 0.2,
                    "fixed start at the origin"
                );
            }
            assert!(
                (start..end).all(|t| goals.row(t) == g),
                "one goal per episode"
            );
        }
        // From the start cell (1, 1) the BFS route to (3, 1) goes east first: the first
        // waypoint lies in cell (1, 2), i.e. x in [4, 5), y in [0, 1).
        if variant == AntmazeVariant::FixedGoal {
            let w = seen_waypoints[0];
            assert!(
                (4.0..5.0).contains(&w[0]) && (0.0..1.0).contains(&w[1]),
                "first waypoint {w:?}"
            );
        }
    }
}

#[test]
fn collect_progress_rates_are_rounded() {
    use subgoal::progress::format_rate;
    assert_eq!(format_rate(9465.9693), "9466/s");
    assert_eq!(format_rate(89.2477), "89.2/s");
    assert_eq!(format_rate(0.534), "0.53/s");
    assert_eq!(format_rate(f64::NAN), "-/s");
    // The collectors label the bar with the env they collect.
    let bar = ProgressBar::hidden();
    collect_rollouts("hopper", 3, 0, None, None, &bar).unwrap();
    assert_eq!(bar.message(), "collect hopper");
}
