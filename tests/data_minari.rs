//! Minari folders written by hand (hdf5 + metadata.json), flattened to D4RL rows.

use std::path::{Path, PathBuf};
use subgoal::Error;
use subgoal::data::minari;

#[path = "common/scratch.rs"]
mod scratch;

use scratch::Scratch;

/// A scratch folder with the `data/` subfolder Minari datasets keep their files in.
fn minari_scratch(name: &str) -> Scratch {
    let dir = Scratch::new("data-minari", name);
    std::fs::create_dir_all(dir.join("data")).unwrap();
    dir
}

/// One episode as Minari stores it. obs row t of episode e = [100 e + t, −t, 0.5 t].
struct Ep {
    steps: usize,
    terminated: bool,
    truncated: bool,
}

fn obs_value(e: usize, t: usize, c: usize) -> f64 {
    [100.0 * e as f64 + t as f64, -(t as f64), 0.5 * t as f64][c]
}

fn write_metadata(dir: &Path, episodes: usize, steps: usize) {
    let meta = serde_json::json!({
        "dataset_id": "test/hand-made-v0",
        "total_episodes": episodes,
        "total_steps": steps,
        "ref_min_score": null,
    });
    std::fs::write(dir.join("data/metadata.json"), meta.to_string()).unwrap();
}

fn write_flat(dir: &Path, eps: &[Ep], edit: impl Fn(usize, &hdf5::Group)) {
    let f = hdf5::File::create(dir.join("data/main_data.hdf5")).unwrap();
    for (e, ep) in eps.iter().enumerate() {
        let g = f.create_group(&format!("episode_{e}")).unwrap();
        let t = ep.steps;
        let obs: Vec<f64> = (0..=t)
            .flat_map(|s| (0..3).map(move |c| obs_value(e, s, c)))
            .collect();
        g.new_dataset::<f64>()
            .shape([t + 1, 3])
            .create("observations")
            .unwrap()
            .write_raw(&obs)
            .unwrap();
        let act: Vec<f32> = (0..t * 2).map(|i| e as f32 + 0.01 * i as f32).collect();
        g.new_dataset::<f32>()
            .shape([t, 2])
            .create("actions")
            .unwrap()
            .write_raw(&act)
            .unwrap();
        let rew: Vec<f64> = (0..t).map(|s| 10.0 * e as f64 + s as f64).collect();
        g.new_dataset::<f64>()
            .shape([t])
            .create("rewards")
            .unwrap()
            .write_raw(&rew)
            .unwrap();
        let mut term = vec![false; t];
        let mut trunc = vec![false; t];
        if t > 0 {
            term[t - 1] = ep.terminated;
            trunc[t - 1] = ep.truncated;
        }
        g.new_dataset::<bool>()
            .shape([t])
            .create("terminations")
            .unwrap()
            .write_raw(&term)
            .unwrap();
        g.new_dataset::<bool>()
            .shape([t])
            .create("truncations")
            .unwrap()
            .write_raw(&trunc)
            .unwrap();
        edit(e, &g);
    }
}

fn dataset_error(e: Error) -> (PathBuf, String, Option<usize>, String) {
    match e {
        Error::Dataset {
            path,
            key,
            row,
            message,
            ..
        } => (path, key, row, message),
        other => panic!("expected Error::Dataset, got {other:?}"),
    }
}

#[test]
fn flattens_episodes_to_d4rl_rows() {
    let dir = minari_scratch("flat");
    let eps = [
        Ep {
            steps: 3,
            terminated: true,
            truncated: false,
        },
        Ep {
            steps: 2,
            terminated: false,
            truncated: true,
        },
        Ep {
            steps: 2,
            terminated: false,
            truncated: false,
        },
    ];
    write_flat(&dir.0, &eps, |_, _| {});
    write_metadata(&dir.0, 3, 7);
    let ds = minari::load(&dir.0).unwrap();
    assert_eq!((ds.len(), ds.obs_dim(), ds.act_dim()), (7, 3, 2));
    // Row layout: episode e step t, the final observation dropped from the rows.
    let expect_rows = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (2, 0), (2, 1)];
    let next = ds.next_observations().unwrap();
    for (row, &(e, t)) in expect_rows.iter().enumerate() {
        let obs: Vec<f32> = (0..3).map(|c| obs_value(e, t, c) as f32).collect();
        assert_eq!(ds.obs(row), obs.as_slice(), "row {row}");
        let succ: Vec<f32> = (0..3).map(|c| obs_value(e, t + 1, c) as f32).collect();
        assert_eq!(
            next.row(row),
            succ.as_slice(),
            "next_observations row {row} is the true successor"
        );
        assert_eq!(ds.rewards()[row], (10 * e + t) as f32);
    }
    assert_eq!(
        ds.terminals(),
        &[false, false, true, false, false, false, false]
    );
    // Episode 1 was truncated; episode 2 had no end flag and is marked as a timeout.
    assert_eq!(
        ds.timeouts(),
        &[false, false, false, false, true, false, true]
    );
    let bounds: Vec<(usize, usize)> = ds.episodes().iter().map(|e| (e.start, e.end)).collect();
    assert_eq!(bounds, [(0, 3), (3, 5), (5, 7)]);
    assert_eq!(ds.source(), Some("minari:test/hand-made-v0"));
    assert!(ds.infos().goal.is_none());
    // The `data` folder itself is accepted too.
    assert_eq!(minari::load(&dir.0.join("data")).unwrap().len(), 7);
}

#[test]
fn episodes_are_read_in_numeric_order() {
    let dir = minari_scratch("order");
    let eps: Vec<Ep> = (0..12)
        .map(|_| Ep {
            steps: 1,
            terminated: true,
            truncated: false,
        })
        .collect();
    write_flat(&dir.0, &eps, |_, _| {});
    write_metadata(&dir.0, 12, 12);
    let ds = minari::load(&dir.0).unwrap();
    let first: Vec<f32> = (0..12).map(|r| ds.obs(r)[0]).collect();
    assert_eq!(
        first,
        (0..12).map(|e| 100.0 * e as f32).collect::<Vec<_>>(),
        "episode_10 comes after episode_9"
    );
}

#[test]
fn dict_observations_concatenate_in_documented_order() {
    let dir = minari_scratch("dict");
    let f = hdf5::File::create(dir.0.join("data/main_data.hdf5")).unwrap();
    let t = 2;
    let g = f.create_group("episode_0").unwrap();
    let obs = g.create_group("observations").unwrap();
    // Created in reverse of the documented order; HDF5 lists them alphabetically anyway.
    let col = |base: f32, dim: usize| -> Vec<f32> {
        (0..(t + 1) * dim).map(|i| base + i as f32).collect()
    };
    obs.new_dataset::<f32>()
        .shape([t + 1, 2])
        .create("desired_goal")
        .unwrap()
        .write_raw(&col(300.0, 2))
        .unwrap();
    obs.new_dataset::<f32>()
        .shape([t + 1, 1])
        .create("achieved_goal")
        .unwrap()
        .write_raw(&col(200.0, 1))
        .unwrap();
    obs.new_dataset::<f32>()
        .shape([t + 1, 3])
        .create("observation")
        .unwrap()
        .write_raw(&col(100.0, 3))
        .unwrap();
    g.new_dataset::<f32>()
        .shape([t, 1])
        .create("actions")
        .unwrap()
        .write_raw(&[0.0f32, 1.0])
        .unwrap();
    g.new_dataset::<f32>()
        .shape([t])
        .create("rewards")
        .unwrap()
        .write_raw(&[0.0f32, 1.0])
        .unwrap();
    g.new_dataset::<bool>()
        .shape([t])
        .create("terminations")
        .unwrap()
        .write_raw(&[false, true])
        .unwrap();
    g.new_dataset::<bool>()
        .shape([t])
        .create("truncations")
        .unwrap()
        .write_raw(&[false, false])
        .unwrap();
    drop(f);
    write_metadata(&dir.0, 1, 2);
    let ds = minari::load(&dir.0).unwrap();
    assert_eq!(ds.obs_dim(), 6);
    // observation (3) + achieved_goal (1) + desired_goal (2), row 1.
    assert_eq!(ds.obs(1), &[103.0, 104.0, 105.0, 201.0, 302.0, 303.0]);
    let goal = ds.infos().goal.as_ref().unwrap();
    assert_eq!((goal.dim(), goal.len()), (2, 2));
    assert_eq!(goal.row(0), &[300.0, 301.0]);
    assert_eq!(
        ds.next_observations().unwrap().row(1),
        &[106.0, 107.0, 108.0, 202.0, 304.0, 305.0]
    );
}

#[test]
fn unsupported_dict_key_is_named() {
    let dir = minari_scratch("dict_bad");
    let f = hdf5::File::create(dir.0.join("data/main_data.hdf5")).unwrap();
    let g = f.create_group("episode_0").unwrap();
    let obs = g.create_group("observations").unwrap();
    obs.new_dataset::<f32>()
        .shape([2, 1])
        .create("observation")
        .unwrap()
        .write_raw(&[0.0f32, 1.0])
        .unwrap();
    obs.new_dataset::<f32>()
        .shape([2, 1])
        .create("image")
        .unwrap()
        .write_raw(&[0.0f32, 1.0])
        .unwrap();
    g.new_dataset::<f32>()
        .shape([1, 1])
        .create("actions")
        .unwrap()
        .write_raw(&[0.0f32])
        .unwrap();
    g.new_dataset::<f32>()
        .shape([1])
        .create("rewards")
        .unwrap()
        .write_raw(&[0.0f32])
        .unwrap();
    g.new_dataset::<bool>()
        .shape([1])
        .create("terminations")
        .unwrap()
        .write_raw(&[true])
        .unwrap();
    g.new_dataset::<bool>()
        .shape([1])
        .create("truncations")
        .unwrap()
        .write_raw(&[false])
        .unwrap();
    drop(f);
    write_metadata(&dir.0, 1, 1);
    let (_, key, _, message) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!(key, "episode_0/observations/image");
    assert!(message.contains("not supported"), "{message}");
}

#[test]
fn malformed_datasets_are_named() {
    let ok = || {
        vec![
            Ep {
                steps: 3,
                terminated: true,
                truncated: false,
            },
            Ep {
                steps: 2,
                terminated: false,
                truncated: true,
            },
        ]
    };
    // metadata.json disagrees with the file.
    let dir = minari_scratch("meta");
    write_flat(&dir.0, &ok(), |_, _| {});
    write_metadata(&dir.0, 2, 6);
    let (path, key, _, _) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!(
        (path, key.as_str()),
        (dir.0.join("data/metadata.json"), "total_steps")
    );
    write_metadata(&dir.0, 3, 5);
    let (_, key, _, _) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!(key, "total_episodes");

    // A termination in the middle of an episode.
    let dir = minari_scratch("mid");
    write_flat(&dir.0, &ok(), |e, g| {
        if e == 0 {
            g.unlink("terminations").unwrap();
            g.new_dataset::<bool>()
                .shape([3])
                .create("terminations")
                .unwrap()
                .write_raw(&[false, true, true])
                .unwrap();
        }
    });
    write_metadata(&dir.0, 2, 5);
    let (path, key, row, _) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!(
        (path, key.as_str(), row),
        (
            dir.0.join("data/main_data.hdf5"),
            "episode_0/terminations",
            Some(1)
        )
    );

    // An empty episode.
    let dir = minari_scratch("empty");
    let eps = vec![
        Ep {
            steps: 2,
            terminated: true,
            truncated: false,
        },
        Ep {
            steps: 0,
            terminated: false,
            truncated: false,
        },
    ];
    write_flat(&dir.0, &eps, |_, _| {});
    write_metadata(&dir.0, 2, 2);
    let (_, key, _, message) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!(key, "episode_1/actions");
    assert!(message.contains("empty episode"), "{message}");

    // observations without the final row.
    let dir = minari_scratch("short_obs");
    write_flat(&dir.0, &ok(), |e, g| {
        if e == 1 {
            g.unlink("observations").unwrap();
            g.new_dataset::<f32>()
                .shape([2, 3])
                .create("observations")
                .unwrap()
                .write_raw(&[0.0f32; 6])
                .unwrap();
        }
    });
    write_metadata(&dir.0, 2, 5);
    let (_, key, _, message) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!(key, "episode_1/observations");
    assert!(message.contains("T + 1"), "{message}");

    // A NaN observation is named by episode and episode-local row.
    let dir = minari_scratch("nan");
    write_flat(&dir.0, &ok(), |e, g| {
        if e == 1 {
            g.unlink("observations").unwrap();
            let mut v = vec![0.0f32; 9];
            v[4] = f32::NAN;
            g.new_dataset::<f32>()
                .shape([3, 3])
                .create("observations")
                .unwrap()
                .write_raw(&v)
                .unwrap();
        }
    });
    write_metadata(&dir.0, 2, 5);
    let (_, key, row, _) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!((key.as_str(), row), ("episode_1/observations", Some(1)));

    // Missing key, missing metadata, broken JSON.
    let dir = minari_scratch("missing");
    write_flat(&dir.0, &ok(), |e, g| {
        if e == 0 {
            g.unlink("rewards").unwrap();
        }
    });
    write_metadata(&dir.0, 2, 5);
    let (_, key, _, message) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!(
        (key.as_str(), message.as_str()),
        ("episode_0/rewards", "is missing")
    );
    std::fs::write(dir.0.join("data/metadata.json"), "{\"total_steps\": ").unwrap();
    let (path, _, _, message) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!(path, dir.0.join("data/metadata.json"));
    assert!(message.contains("not valid JSON"), "{message}");
    std::fs::remove_file(dir.0.join("data/metadata.json")).unwrap();
    let (_, key, _, _) = dataset_error(minari::load(&dir.0).unwrap_err());
    assert_eq!(key, "metadata.json");
}
