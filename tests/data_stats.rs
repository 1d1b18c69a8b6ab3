//! Seed 003 Table 1 statistics and the return-quantile "refined dataset" on hand-made
//! returns.

use std::path::PathBuf;
use subgoal::data::stats::{dataset_stats, episode_returns, quantile};
use subgoal::data::{
    Dataset, DatasetParts, Infos, Rows, d4rl, filter_by_return_quantile, filter_file, info_report,
};

/// Four episodes with returns 1, 2, 3, 10 (lengths 2, 1, 3, 2); the last is an unterminated
/// tail. Row r has obs [r, episode].
fn hand_made() -> Dataset {
    // (length, rewards, end flag: 't' terminal, 'o' timeout, '-' none)
    let eps: [(&[f32], char); 4] = [
        (&[0.5, 0.5], 't'),
        (&[2.0], 'o'),
        (&[1.0, 1.0, 1.0], 't'),
        (&[4.0, 6.0], '-'),
    ];
    let (mut obs, mut rewards, mut terminals, mut timeouts) = (vec![], vec![], vec![], vec![]);
    for (e, (r, end)) in eps.iter().enumerate() {
        for (t, &x) in r.iter().enumerate() {
            obs.extend_from_slice(&[rewards.len() as f32, e as f32]);
            rewards.push(x);
            let last = t + 1 == r.len();
            terminals.push(last && *end == 't');
            timeouts.push(last && *end == 'o');
        }
    }
    let n = rewards.len();
    Dataset::new(DatasetParts {
        origin: PathBuf::from("<memory>"),
        observations: Rows::new(obs, 2),
        actions: Rows::new(vec![0.0; n], 1),
        rewards,
        terminals,
        timeouts,
        next_observations: None,
        infos: Infos {
            goal: Some(Rows::new((0..n * 2).map(|i| i as f32).collect(), 2)),
            qpos: None,
            qvel: None,
        },
        source: Some("hand".into()),
    })
    .unwrap()
}

#[path = "common/scratch.rs"]
mod scratch;

use scratch::Scratch;

#[test]
fn table1_statistics_by_hand() {
    let ds = hand_made();
    assert_eq!(episode_returns(&ds), [1.0, 2.0, 3.0, 10.0]);
    let s = dataset_stats(&ds);
    assert_eq!(
        (s.rows, s.transitions, s.terminals, s.timeouts, s.has_tail),
        (8, 6, 2, 1, true)
    );
    assert_eq!((s.min_length, s.max_length, s.mean_length), (1, 3, 2.0));
    let r = s.returns;
    assert_eq!((r.episodes, r.max, r.min, r.mean), (4, 10.0, 1.0, 4.0));
    // ((1−4)² + (2−4)² + (3−4)² + (10−4)²) / 4 = 50 / 4.
    assert_eq!(r.variance, 12.5);
    assert!((r.std - 12.5f64.sqrt()).abs() < 1e-12);
    assert_eq!(s.reward_sum, 16.0);
}

#[test]
fn quantile_matches_numpy_linear() {
    let v = [10.0, 1.0, 3.0, 2.0];
    // numpy.quantile([1, 2, 3, 10], q): 0.5 → 2.5, 0.25 → 1.75, 0.9 → 7.9, 0 → 1, 1 → 10.
    for (q, want) in [
        (0.5, 2.5),
        (0.25, 1.75),
        (0.9, 7.9),
        (0.0, 1.0),
        (1.0, 10.0),
    ] {
        assert!((quantile(&v, q).unwrap() - want).abs() < 1e-12, "q = {q}");
    }
    assert!(quantile(&v, 1.5).is_err());
    assert!(quantile(&v, -0.1).is_err());
    assert!(quantile(&[], 0.5).is_err());
}

#[test]
fn quantile_filter_keeps_whole_episodes_in_order() {
    let ds = hand_made();
    // Threshold 2.5: episodes 2 (return 3) and 3 (return 10, the tail).
    let kept = filter_by_return_quantile(&ds, 0.5).unwrap();
    assert_eq!(episode_returns(&kept), [3.0, 10.0]);
    assert_eq!(kept.len(), 5);
    let src_rows: Vec<f32> = (0..kept.len()).map(|r| kept.obs(r)[0]).collect();
    assert_eq!(src_rows, [3.0, 4.0, 5.0, 6.0, 7.0]);
    assert_eq!(kept.terminals(), &[false, false, true, false, false]);
    assert!(kept.episodes().last().unwrap().is_tail());
    assert_eq!(
        kept.infos().goal.as_ref().unwrap().row(0),
        &[6.0, 7.0],
        "infos follow their rows"
    );

    assert_eq!(filter_by_return_quantile(&ds, 0.0).unwrap().len(), ds.len());
    assert_eq!(
        episode_returns(&filter_by_return_quantile(&ds, 1.0).unwrap()),
        [10.0]
    );
    // Ties at the threshold are kept (>=).
    assert_eq!(
        episode_returns(&filter_by_return_quantile(&ds, 1.0 / 3.0).unwrap()),
        [2.0, 3.0, 10.0]
    );
    assert!(filter_by_return_quantile(&ds, 2.0).is_err());
}

#[test]
fn info_report_and_filter_file() {
    let dir = Scratch::new("data-stats", "files");
    let input = dir.0.join("in.hdf5");
    let output = dir.0.join("refined/out.hdf5");
    d4rl::save(&input, &hand_made(), "hand").unwrap();

    let report = info_report(&input).unwrap();
    for needle in [
        "D4RL HDF5",
        "observations",
        "(8 x 2)",
        "infos/goal",
        "Statistics",
        "12.50",
        "3.54",
        "10.00",
        "rows: 8",
    ] {
        assert!(
            report.contains(needle),
            "report lacks {needle:?}:\n{report}"
        );
    }

    let summary = filter_file(&input, &output, 0.5).unwrap();
    assert_eq!((summary.episodes_before, summary.episodes_after), (4, 2));
    assert_eq!((summary.rows_before, summary.rows_after), (8, 5));
    assert_eq!(summary.threshold, 2.5);
    assert_eq!(summary.returns_after.mean, 6.5);
    let shown = summary.to_string();
    assert!(
        shown.contains("kept 2 of 4 episodes") && shown.contains("out.hdf5"),
        "{shown}"
    );
    let back = d4rl::load(&output).unwrap();
    assert_eq!(episode_returns(&back), [3.0, 10.0]);
    let source = back.source().unwrap();
    assert!(
        source.contains("--quantile 0.5") && source.contains("(from: hand)"),
        "{source}"
    );

    assert!(
        filter_file(&input, &input, 0.5).is_err(),
        "refuses to overwrite its input"
    );
    assert!(filter_file(&input, &output, 1.2).is_err());
    assert!(info_report(&dir.0.join("missing.hdf5")).is_err());
}

// ---------------------------------------------------------------- D4RL normalised score

fn close(got: f64, want: f64, what: &str) {
    assert!((got - want).abs() < 1e-9, "{what}: {got} vs {want}");
}

#[test]
fn d4rl_normalized_score_by_hand() {
    use subgoal::eval::{normalized_score, reference_scores};
    // ../shared/reference/d4rl-and-envs.md: score = 100·(return − REF_MIN)/(REF_MAX − REF_MIN),
    //   hopper-*-v2        REF_MIN −20.272305  REF_MAX 3234.3
    //   maze2d-medium-v1   REF_MIN 13.13       REF_MAX 277.39
    assert_eq!(reference_scores("hopper"), Some((-20.272305, 3234.3)));
    assert_eq!(reference_scores("maze2d-medium-v1"), Some((13.13, 277.39)));
    let hopper = |r: f64| normalized_score("hopper", r).unwrap();
    // The references themselves map to 0 and 100.
    close(hopper(-20.272305), 0.0, "hopper REF_MIN");
    close(hopper(3234.3), 100.0, "hopper REF_MAX");
    // 1000: 100·(1000 + 20.272305)/(3234.3 + 20.272305) = 102027.2305/3254.572305 = 31.348890.
    close(hopper(1000.0), 31.348890403588, "hopper 1000");
    // 3000: 100·3020.272305/3254.572305 = 92.800897.
    close(hopper(3000.0), 92.800897382429, "hopper 3000");
    // A return of 0 is above REF_MIN: 100·20.272305/3254.572305 = 0.622887.
    close(hopper(0.0), 0.622886914169, "hopper 0");
    let medium = |r: f64| normalized_score("maze2d-medium-v1", r).unwrap();
    // Half way, (13.13 + 277.39)/2 = 145.26 → 50.
    close(medium(145.26), 50.0, "maze2d-medium midpoint");
    close(medium(13.13), 0.0, "maze2d-medium REF_MIN");
    // 100: 100·(100 − 13.13)/(277.39 − 13.13) = 8687/264.26 = 32.872928.
    close(medium(100.0), 32.872928176796, "maze2d-medium 100");
    // Not clipped: 1000 → 100·986.87/264.26 = 373.446606; below REF_MIN → negative.
    close(medium(1000.0), 373.446605615682, "maze2d-medium 1000");
    close(medium(0.0), -100.0 * 13.13 / 264.26, "maze2d-medium 0");
    // The other layouts have their own references (umaze 23.85 → 0).
    close(
        normalized_score("maze2d-umaze", 23.85).unwrap(),
        0.0,
        "umaze",
    );
    // Envs without D4RL references have no score.
    assert_eq!(normalized_score("reacher", 1.0), None);
    assert_eq!(normalized_score("no-such-env", 1.0), None);
}

#[test]
fn eval_report_scores_and_success_rate_by_hand() {
    use subgoal::env::{EnvSpec, GoalSpec};
    use subgoal::eval::EvalReport;
    let spec = |name: &'static str, goal: Option<GoalSpec>| EnvSpec {
        name,
        reference: "hand",
        obs_dim: 4,
        act_dim: 2,
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        max_episode_steps: 600,
        dt: 0.01,
        goal,
    };
    let goal = GoalSpec {
        obs_indices: vec![0, 1],
        success_radius: 0.5,
    };
    let maze = spec("maze2d-medium", Some(goal.clone()));
    // Returns 145.26, 13.13, 277.39, 100 → scores 50, 0, 100, 32.872928:
    // mean 182.872928/4 = 45.718232, population std 36.124792.
    let r = EvalReport::from_episodes(
        &maze,
        vec![145.26, 13.13, 277.39, 100.0],
        &[true, false, true, true],
        &[600, 600, 250, 100],
    );
    assert_eq!(r.episodes, 4);
    close(r.score_mean.unwrap(), 45.718232044199, "score mean");
    close(r.score_std.unwrap(), 36.124792186004, "score std");
    // Return mean (145.26 + 13.13 + 277.39 + 100)/4 = 133.945.
    close(r.return_mean, 133.945, "return mean");
    // Success: 3 of 4 episodes reached the goal.
    assert_eq!(r.success_rate, Some(0.75));
    close(r.mean_length, 387.5, "mean length");
    // Locomotion: a score but no success rate, whatever the flags say.
    let hop = EvalReport::from_episodes(
        &spec("hopper", None),
        vec![1000.0, 3234.3],
        &[true, true],
        &[1000, 1000],
    );
    // Scores 31.348890 and 100: mean 65.674445, std 34.325555.
    close(hop.score_mean.unwrap(), 65.674445201794, "hopper mean");
    close(hop.score_std.unwrap(), 34.325554798206, "hopper std");
    assert_eq!(hop.success_rate, None);
    let none = EvalReport::from_episodes(&spec("reacher", None), vec![1.0], &[false], &[50]);
    assert_eq!((none.score_mean, none.score_std), (None, None));
    // The success rule: ||achieved − goal|| ≤ 0.5, the boundary included (goal (6, 6), the
    // medium maze's fixed target).
    assert!(goal.is_success(&[6.5, 6.0], &[6.0, 6.0]));
    assert!(goal.is_success(&[6.0, 5.5], &[6.0, 6.0]));
    assert!(!goal.is_success(&[6.5, 6.01], &[6.0, 6.0]));
    assert!(!goal.is_success(&[5.49, 6.0], &[6.0, 6.0]));
}
