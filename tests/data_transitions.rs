//! Episode splitting and the D4RL `qlearning_dataset` transition view on hand-made rows.

use std::path::PathBuf;
use subgoal::data::{Dataset, DatasetParts, Infos, Rows, TransitionBatch, UniformSampler};

/// 10 rows, obs[i] = [i, 10 i]: terminal at 2, timeout at 5, terminal+timeout at 7,
/// unterminated tail 8..10. The file's next_observations are deliberately wrong.
fn hand_made() -> Dataset {
    let n = 10;
    let mut terminals = vec![false; n];
    let mut timeouts = vec![false; n];
    terminals[2] = true;
    timeouts[5] = true;
    terminals[7] = true;
    timeouts[7] = true;
    Dataset::new(DatasetParts {
        origin: PathBuf::from("<memory>"),
        observations: Rows::new(
            (0..n).flat_map(|i| [i as f32, 10.0 * i as f32]).collect(),
            2,
        ),
        actions: Rows::new((0..n).map(|i| -(i as f32)).collect(), 1),
        rewards: (0..n).map(|i| 100.0 + i as f32).collect(),
        terminals,
        timeouts,
        next_observations: Some(Rows::new(vec![-999.0; n * 2], 2)),
        infos: Infos::default(),
        source: None,
    })
    .unwrap()
}

#[test]
fn episodes_split_at_terminals_and_timeouts_with_the_tail_counted() {
    let ds = hand_made();
    let eps: Vec<(usize, usize, bool, bool)> = ds
        .episodes()
        .iter()
        .map(|e| (e.start, e.end, e.terminal, e.timeout))
        .collect();
    assert_eq!(
        eps,
        [
            (0, 3, true, false),
            (3, 6, false, true),
            (6, 8, true, true),
            (8, 10, false, false)
        ]
    );
    assert!(ds.episodes()[3].is_tail());
    assert_eq!(ds.row_episode(), &[0, 0, 0, 1, 1, 1, 2, 2, 3, 3]);
    assert_eq!(ds.episode_of(7).start, 6);
}

#[test]
fn transition_view_follows_qlearning_dataset() {
    let ds = hand_made();
    let tr = ds.transitions();
    // Dropped: 5 (timeout), 7 (timeout, even though also terminal), 9 (last row).
    assert_eq!(tr.rows(), &[0, 1, 2, 3, 4, 6, 8]);
    // Terminal row 2 is kept with mask 0.
    assert_eq!(tr.masks(), &[1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
    // Built once: the same allocation on every call.
    assert!(std::ptr::eq(tr, ds.transitions()));
}

#[test]
fn sampled_transitions_use_the_next_row_not_the_files_next_observations() {
    let ds = hand_made();
    let mut sampler = UniformSampler::new(&ds, 7).unwrap();
    let mut batch = TransitionBatch::for_dataset(&ds, 64);
    let mut seen = [false; 10];
    for _ in 0..20 {
        sampler.sample_into(&mut batch);
        for b in 0..batch.len() {
            let row = batch.rows[b] as usize;
            seen[row] = true;
            assert_eq!(
                &batch.obs[b * 2..b * 2 + 2],
                &[row as f32, 10.0 * row as f32]
            );
            assert_eq!(
                &batch.next_obs[b * 2..b * 2 + 2],
                &[(row + 1) as f32, 10.0 * (row + 1) as f32]
            );
            assert_eq!(batch.actions[b], -(row as f32));
            assert_eq!(batch.rewards[b], 100.0 + row as f32);
            assert_eq!(batch.masks[b], if row == 2 { 0.0 } else { 1.0 });
        }
    }
    let expected = [
        true, true, true, true, true, false, true, false, true, false,
    ];
    assert_eq!(
        seen, expected,
        "every valid row is sampled, no dropped row ever is"
    );
}

#[test]
fn select_episodes_keeps_boundaries_and_rejects_reordering() {
    let ds = hand_made();
    let sub = ds.select_episodes(&[1, 3]).unwrap();
    assert_eq!(sub.len(), 5);
    let eps: Vec<(usize, usize, bool)> = sub
        .episodes()
        .iter()
        .map(|e| (e.start, e.end, e.is_tail()))
        .collect();
    assert_eq!(eps, [(0, 3, false), (3, 5, true)]);
    assert_eq!(sub.obs(3), &[8.0, 80.0]);
    assert_eq!(sub.next_observations().unwrap().len(), 5);
    assert_eq!(sub.transitions().rows(), &[0, 1, 3]);
    assert!(ds.select_episodes(&[3, 1]).is_err());
    assert!(ds.select_episodes(&[4]).is_err());
}

#[test]
fn empty_dataset_and_too_short_view_are_errors() {
    let empty = Dataset::new(DatasetParts {
        origin: PathBuf::from("empty.hdf5"),
        observations: Rows::new(vec![], 3),
        actions: Rows::new(vec![], 1),
        rewards: vec![],
        terminals: vec![],
        timeouts: vec![],
        next_observations: None,
        infos: Infos::default(),
        source: None,
    });
    let msg = empty.unwrap_err().to_string();
    assert!(
        msg.contains("empty.hdf5") && msg.contains("observations") && msg.contains("no rows"),
        "{msg}"
    );

    let one = Dataset::new(DatasetParts {
        origin: PathBuf::from("one.hdf5"),
        observations: Rows::new(vec![1.0, 2.0], 2),
        actions: Rows::new(vec![0.0], 1),
        rewards: vec![0.0],
        terminals: vec![false],
        timeouts: vec![false],
        next_observations: None,
        infos: Infos::default(),
        source: None,
    })
    .unwrap();
    assert!(one.transitions().is_empty());
    assert!(UniformSampler::new(&one, 0).is_err());
}
