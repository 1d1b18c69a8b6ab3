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
