//! D4RL HDF5 reading and writing: round trips, accepted datatypes, and errors that name the
//! file, the key and the row.

use hdf5::types::{EnumMember, EnumType, H5Type, IntSize, TypeDescriptor};
use std::path::{Path, PathBuf};
use subgoal::Error;
use subgoal::data::{Dataset, DatasetParts, Infos, Rows, d4rl};
use subgoal::env::{EnvSpec, GoalSpec};

/// A fresh scratch folder per test (no tempfile crate): removed on drop.
#[path = "common/scratch.rs"]
mod scratch;

use scratch::Scratch;

fn seq(n: usize, scale: f32, offset: f32) -> Vec<f32> {
    (0..n).map(|i| i as f32 * scale + offset).collect()
}

/// 7 rows: terminal at 2, timeout at 4, unterminated tail 5..7; every key present.
fn full_dataset() -> Dataset {
    let n = 7;
    Dataset::new(DatasetParts {
        origin: PathBuf::from("<memory>"),
        observations: Rows::new(seq(n * 3, 0.5, -1.0), 3),
        actions: Rows::new(seq(n * 2, -0.25, 0.1), 2),
        rewards: seq(n, 1.5, 0.0),
        terminals: vec![false, false, true, false, false, false, false],
        timeouts: vec![false, false, false, false, true, false, false],
        next_observations: Some(Rows::new(seq(n * 3, 0.5, 0.5), 3)),
        infos: Infos {
            goal: Some(Rows::new(seq(n * 2, 0.1, 3.0), 2)),
            qpos: Some(Rows::new(seq(n * 4, 0.01, 0.0), 4)),
            qvel: Some(Rows::new(seq(n * 3, -0.02, 1.0), 3)),
        },
        source: None,
    })
    .unwrap()
}

fn dataset_error(e: Error) -> (PathBuf, String, Option<usize>, String) {
    match e {
        Error::Dataset {
            path,
            key,
            row,
            message,
            fix,
        } => {
            assert!(!fix.is_empty(), "every dataset error carries a fix");
            (path, key, row, message)
        }
        other => panic!("expected Error::Dataset, got {other:?}"),
    }
}

#[test]
fn round_trip_keeps_every_key() {
    let dir = Scratch::new("data-d4rl", "round_trip");
    let path = dir.join("full.hdf5");
    let ds = full_dataset();
    d4rl::save(&path, &ds, "unit test").unwrap();
    let back = d4rl::load(&path).unwrap();
    assert_eq!(back.observations(), ds.observations());
    assert_eq!(back.actions(), ds.actions());
    assert_eq!(back.rewards(), ds.rewards());
    assert_eq!(back.terminals(), ds.terminals());
    assert_eq!(back.timeouts(), ds.timeouts());
    assert_eq!(back.next_observations(), ds.next_observations());
    assert_eq!(back.infos(), ds.infos());
    assert_eq!(back.episodes(), ds.episodes());
    assert_eq!(back.source(), Some("unit test"));
    assert_eq!(back.origin(), path.as_path());
    let keys: Vec<String> = d4rl::list_keys(&path)
        .unwrap()
        .into_iter()
        .map(|k| k.key)
        .collect();
    assert_eq!(
        keys,
        [
            "actions",
            "infos/goal",
            "infos/qpos",
            "infos/qvel",
            "metadata/source",
            "next_observations",
            "observations",
            "rewards",
            "terminals",
            "timeouts"
        ]
    );
}

#[test]
fn flags_are_written_as_h5py_bool_enum() {
    let dir = Scratch::new("data-d4rl", "bool_enum");
    let path = dir.join("flags.hdf5");
    d4rl::save(&path, &full_dataset(), "t").unwrap();
    let file = hdf5::File::open(&path).unwrap();
    for key in ["terminals", "timeouts"] {
        let ds = file.dataset(key).unwrap();
        // hdf5-metno reports Boolean only for a 1-byte enum with exactly FALSE=0, TRUE=1:
        // the type h5py creates for numpy bool.
        assert_eq!(
            ds.dtype().unwrap().to_descriptor().unwrap(),
            TypeDescriptor::Boolean,
            "{key}"
        );
        assert_eq!(ds.dtype().unwrap().size(), 1);
        assert_eq!(ds.shape(), vec![7]);
    }
    assert_eq!(file.dataset("rewards").unwrap().shape(), vec![7]);
    assert_eq!(file.dataset("observations").unwrap().shape(), vec![7, 3]);
}

/// Writes the required keys with chosen types; `extra` adds more.
fn write_raw_file(path: &Path, n: usize, extra: impl FnOnce(&hdf5::File)) {
    let f = hdf5::File::create(path).unwrap();
    let obs: Vec<f64> = (0..n * 2).map(|i| i as f64 * 0.25).collect();
    f.new_dataset::<f64>()
        .shape([n, 2])
        .create("observations")
        .unwrap()
        .write_raw(&obs)
        .unwrap();
    let act: Vec<f64> = (0..n).map(|i| -(i as f64)).collect();
    f.new_dataset::<f64>()
        .shape([n, 1])
        .create("actions")
        .unwrap()
        .write_raw(&act)
        .unwrap();
    let rew: Vec<f64> = (0..n).map(|i| i as f64 + 0.5).collect();
    f.new_dataset::<f64>()
        .shape([n])
        .create("rewards")
        .unwrap()
        .write_raw(&rew)
        .unwrap();
    let mut term = vec![0u8; n];
    term[1] = 1;
    f.new_dataset::<u8>()
        .shape([n])
        .create("terminals")
        .unwrap()
        .write_raw(&term)
        .unwrap();
    let mut tout = vec![0i8; n];
    tout[3] = 1;
    f.new_dataset::<i8>()
        .shape([n])
        .create("timeouts")
        .unwrap()
        .write_raw(&tout)
        .unwrap();
    extra(&f);
}

#[test]
fn reads_float64_columns_integer_flags_and_missing_optional_keys() {
    let dir = Scratch::new("data-d4rl", "f64_u8");
    let path = dir.join("f64.hdf5");
    write_raw_file(&path, 5, |f| {
        let infos = f.create_group("infos").unwrap();
        let qpos: Vec<f64> = (0..15).map(|i| 1e-3 * i as f64).collect();
        infos
            .new_dataset::<f64>()
            .shape([5, 3])
            .create("qpos")
            .unwrap()
            .write_raw(&qpos)
            .unwrap();
        // metadata other than `source` is ignored, even of odd types.
        let meta = f.create_group("metadata").unwrap();
        meta.new_dataset::<i32>()
            .shape([2])
            .create("iteration")
            .unwrap()
            .write_raw(&[1, 2])
            .unwrap();
    });
    let ds = d4rl::load(&path).unwrap();
    assert_eq!((ds.len(), ds.obs_dim(), ds.act_dim()), (5, 2, 1));
    assert_eq!(ds.obs(3), &[1.5, 1.75]);
    assert_eq!(ds.actions().as_slice(), &[0.0, -1.0, -2.0, -3.0, -4.0]);
    assert_eq!(ds.rewards(), &[0.5, 1.5, 2.5, 3.5, 4.5]);
    assert_eq!(ds.terminals(), &[false, true, false, false, false]);
    assert_eq!(ds.timeouts(), &[false, false, false, true, false]);
    let qpos = ds.infos().qpos.as_ref().unwrap();
    assert_eq!(qpos.dim(), 3);
    assert!((qpos.row(4)[2] - 0.014).abs() < 1e-7);
    assert!(ds.infos().goal.is_none() && ds.infos().qvel.is_none());
    assert!(ds.next_observations().is_none());
    assert_eq!(ds.source(), None);
    // Episodes: [0,1] terminal, [2,3] timeout, [4] tail.
    let bounds: Vec<(usize, usize)> = ds.episodes().iter().map(|e| (e.start, e.end)).collect();
    assert_eq!(bounds, [(0, 2), (2, 4), (4, 5)]);
}

/// An i8 with the bool enum type, to write bytes h5py never would.
#[derive(Clone, Copy)]
#[repr(transparent)]
struct RawBool(#[allow(dead_code)] i8);

unsafe impl H5Type for RawBool {
    fn type_descriptor() -> TypeDescriptor {
        TypeDescriptor::Enum(EnumType {
            size: IntSize::U1,
            signed: true,
            members: vec![
                EnumMember {
                    name: "FALSE".into(),
                    value: 0,
                },
                EnumMember {
                    name: "TRUE".into(),
                    value: 1,
                },
            ],
        })
    }
}

#[test]
fn bool_enum_flags_read_and_bad_bytes_are_rejected() {
    let dir = Scratch::new("data-d4rl", "bool_bytes");
    let good = dir.join("good.hdf5");
    write_raw_file(&good, 4, |f| {
        f.unlink("terminals").unwrap();
        let v = [RawBool(0), RawBool(1), RawBool(0), RawBool(0)];
        f.new_dataset::<RawBool>()
            .shape([4])
            .create("terminals")
            .unwrap()
            .write_raw(&v[..])
            .unwrap();
    });
    assert_eq!(
        d4rl::load(&good).unwrap().terminals(),
        &[false, true, false, false]
    );

    let bad = dir.join("bad.hdf5");
    write_raw_file(&bad, 4, |f| {
        f.unlink("terminals").unwrap();
        let v = [RawBool(0), RawBool(1), RawBool(2), RawBool(0)];
        f.new_dataset::<RawBool>()
            .shape([4])
            .create("terminals")
            .unwrap()
            .write_raw(&v[..])
            .unwrap();
    });
    let (path, key, row, message) = dataset_error(d4rl::load(&bad).unwrap_err());
    assert_eq!(
        (path, key.as_str(), row),
        (bad.clone(), "terminals", Some(2))
    );
    assert!(message.contains("neither 0 nor 1"), "{message}");

    let three = dir.join("three.hdf5");
    write_raw_file(&three, 4, |f| {
        f.unlink("timeouts").unwrap();
        f.new_dataset::<u8>()
            .shape([4])
            .create("timeouts")
            .unwrap()
            .write_raw(&[0u8, 0, 0, 3])
            .unwrap();
    });
    let (_, key, row, _) = dataset_error(d4rl::load(&three).unwrap_err());
    assert_eq!((key.as_str(), row), ("timeouts", Some(3)));
}

#[test]
fn non_hdf5_and_truncated_files_get_clear_errors() {
    let dir = Scratch::new("data-d4rl", "bad_files");
    let text = dir.join("notes.hdf5");
    std::fs::write(&text, "this is not an HDF5 file at all, just some text\n").unwrap();
    let e = d4rl::load(&text).unwrap_err();
    let shown = e.to_string();
    assert!(
        shown.contains(&text.display().to_string()) && shown.contains("not an HDF5 file"),
        "{shown}"
    );

    let full = dir.join("full.hdf5");
    d4rl::save(&full, &full_dataset(), "t").unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let cut = dir.join("cut.hdf5");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let (path, key, _, message) = dataset_error(d4rl::load(&cut).unwrap_err());
    assert_eq!((path, key.as_str()), (cut.clone(), "/"));
    assert!(message.contains("truncated"), "{message}");

    let missing = dir.join("nope.hdf5");
    let (path, _, _, message) = dataset_error(d4rl::load(&missing).unwrap_err());
    assert_eq!(path, missing);
    assert!(message.contains("cannot read"), "{message}");
}

#[test]
fn non_finite_rows_are_named() {
    let dir = Scratch::new("data-d4rl", "nan");
    let path = dir.join("nan.hdf5");
    write_raw_file(&path, 6, |f| {
        f.unlink("rewards").unwrap();
        let mut rew = vec![0.0f64; 6];
        rew[4] = f64::NAN;
        f.new_dataset::<f64>()
            .shape([6])
            .create("rewards")
            .unwrap()
            .write_raw(&rew)
            .unwrap();
    });
    let (p, key, row, _) = dataset_error(d4rl::load(&path).unwrap_err());
    assert_eq!((p, key.as_str(), row), (path.clone(), "rewards", Some(4)));

    // A float64 too large for f32 becomes Inf and is reported, not clamped.
    let big = dir.join("big.hdf5");
    write_raw_file(&big, 6, |f| {
        f.unlink("observations").unwrap();
        let mut obs = vec![0.0f64; 12];
        obs[7] = 1e300;
        f.new_dataset::<f64>()
            .shape([6, 2])
            .create("observations")
            .unwrap()
            .write_raw(&obs)
            .unwrap();
    });
    let (_, key, row, message) = dataset_error(d4rl::load(&big).unwrap_err());
    assert_eq!((key.as_str(), row), ("observations", Some(3)));
    assert!(message.contains("column 1"), "{message}");

    // In memory too.
    let mut obs = seq(12, 1.0, 0.0);
    obs[5] = f32::INFINITY;
    let e = Dataset::new(DatasetParts {
        origin: PathBuf::from("collected.hdf5"),
        observations: Rows::new(obs, 2),
        actions: Rows::new(vec![0.0; 6], 1),
        rewards: vec![0.0; 6],
        terminals: vec![false; 6],
        timeouts: vec![false; 6],
        next_observations: None,
        infos: Infos::default(),
        source: None,
    })
    .unwrap_err();
    let (p, key, row, _) = dataset_error(e);
    assert_eq!(
        (p, key.as_str(), row),
        (PathBuf::from("collected.hdf5"), "observations", Some(2))
    );
}

#[test]
fn length_mismatch_and_missing_keys_are_named() {
    let dir = Scratch::new("data-d4rl", "lengths");
    let path = dir.join("short.hdf5");
    write_raw_file(&path, 6, |f| {
        f.unlink("actions").unwrap();
        f.new_dataset::<f32>()
            .shape([5, 1])
            .create("actions")
            .unwrap()
            .write_raw(&[0.0f32; 5])
            .unwrap();
    });
    let (p, key, row, message) = dataset_error(d4rl::load(&path).unwrap_err());
    assert_eq!((p, key.as_str(), row), (path.clone(), "actions", None));
    assert!(
        message.contains("5 rows") && message.contains("6"),
        "{message}"
    );

    let goal = dir.join("goal.hdf5");
    write_raw_file(&goal, 6, |f| {
        let infos = f.create_group("infos").unwrap();
        infos
            .new_dataset::<f32>()
            .shape([7, 2])
            .create("goal")
            .unwrap()
            .write_raw(&[0.0f32; 14])
            .unwrap();
    });
    let (_, key, _, _) = dataset_error(d4rl::load(&goal).unwrap_err());
    assert_eq!(key, "infos/goal");

    let next = dir.join("next.hdf5");
    write_raw_file(&next, 6, |f| {
        f.new_dataset::<f32>()
            .shape([6, 3])
            .create("next_observations")
            .unwrap()
            .write_raw(&[0.0f32; 18])
            .unwrap();
    });
    let (_, key, _, message) = dataset_error(d4rl::load(&next).unwrap_err());
    assert_eq!(key, "next_observations");
    assert!(message.contains("3 columns"), "{message}");

    let no_timeouts = dir.join("no_timeouts.hdf5");
    write_raw_file(&no_timeouts, 6, |f| f.unlink("timeouts").unwrap());
    let (_, key, _, message) = dataset_error(d4rl::load(&no_timeouts).unwrap_err());
    assert_eq!((key.as_str(), message.as_str()), ("timeouts", "is missing"));

    let float_flags = dir.join("float_flags.hdf5");
    write_raw_file(&float_flags, 6, |f| {
        f.unlink("terminals").unwrap();
        f.new_dataset::<f32>()
            .shape([6])
            .create("terminals")
            .unwrap()
            .write_raw(&[0.0f32; 6])
            .unwrap();
    });
    let (_, key, _, message) = dataset_error(d4rl::load(&float_flags).unwrap_err());
    assert_eq!(key, "terminals");
    assert!(message.contains("float32"), "{message}");
}

fn maze_spec() -> EnvSpec {
    EnvSpec {
        name: "maze2d-umaze",
        reference: "test",
        obs_dim: 4,
        act_dim: 2,
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        max_episode_steps: 300,
        dt: 0.01,
        goal: Some(GoalSpec {
            obs_indices: vec![0, 1],
            success_radius: 0.5,
        }),
    }
}

#[test]
fn dims_are_checked_against_the_env() {
    let ds = full_dataset(); // obs 3, act 2, goal 2
    let spec = maze_spec();
    let (_, key, _, message) = dataset_error(ds.check_env(&spec).unwrap_err());
    assert_eq!(key, "observations");
    assert!(
        message.contains("3 columns") && message.contains("maze2d-umaze") && message.contains("4"),
        "{message}"
    );

    let spec3 = EnvSpec {
        obs_dim: 3,
        act_dim: 3,
        ..maze_spec()
    };
    let (_, key, _, _) = dataset_error(ds.check_env(&spec3).unwrap_err());
    assert_eq!(key, "actions");

    let spec_goal3 = EnvSpec {
        obs_dim: 3,
        goal: Some(GoalSpec {
            obs_indices: vec![0, 1, 2],
            success_radius: 0.5,
        }),
        ..maze_spec()
    };
    let (_, key, _, _) = dataset_error(ds.check_env(&spec_goal3).unwrap_err());
    assert_eq!(key, "infos/goal");

    let ok = EnvSpec {
        obs_dim: 3,
        ..maze_spec()
    };
    ds.check_env(&ok).unwrap();
}

#[test]
fn writes_are_atomic() {
    let dir = Scratch::new("data-d4rl", "atomic");
    let path = dir.join("out.hdf5");
    std::fs::write(&path, b"old contents").unwrap();
    d4rl::save(&path, &full_dataset(), "t").unwrap();
    assert_eq!(d4rl::load(&path).unwrap().len(), 7);
    let names: Vec<String> = std::fs::read_dir(&dir.0)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names, ["out.hdf5"], "no temporary file is left behind");
    assert_eq!(
        d4rl::temp_path(&path)
            .file_name()
            .unwrap()
            .to_str()
            .unwrap(),
        format!("out.hdf5.tmp{}", std::process::id())
    );

    // A write that fails leaves the file already there as it was: here the temporary name is
    // taken (by a folder), so only a save that wrote in place could succeed.
    let before = std::fs::read(&path).unwrap();
    std::fs::create_dir(d4rl::temp_path(&path)).unwrap();
    let other = full_dataset().select_episodes(&[0]).unwrap();
    assert!(d4rl::save(&path, &other, "t").is_err());
    assert_eq!(
        std::fs::read(&path).unwrap(),
        before,
        "the old file is untouched"
    );
    assert_eq!(d4rl::load(&path).unwrap().len(), 7);
    std::fs::remove_dir(d4rl::temp_path(&path)).unwrap();

    // An existing dataset is only replaced on request (the CLI's --force), and filtering a
    // file into itself is refused under any spelling of its path.
    let err = d4rl::check_output(&path, false).unwrap_err().to_string();
    assert!(
        err.contains("out.hdf5 already exists") && err.contains("--force"),
        "{err}"
    );
    d4rl::check_output(&path, true).unwrap();
    d4rl::check_output(&dir.join("new.hdf5"), false).unwrap();
    let respelled = dir.join(".").join("out.hdf5");
    let err = subgoal::data::filter_file(&path, &respelled, 0.5)
        .unwrap_err()
        .to_string();
    assert!(err.contains("is the input file"), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), before);
}
