//! Temporary files and folders of killed writers: the next write of the same target removes
//! those of dead processes (a checkpoint's `.NAME.tmp-<pid>-<n>/`, a dataset's or report's
//! `FILE.tmp<pid>`) and keeps those of live ones, our own other writes in flight included.

#[path = "common/children.rs"]
#[allow(dead_code)] // the interrupt helpers are for other binaries
mod children;
#[path = "common/scratch.rs"]
mod scratch;

use burn::tensor::Device;
use rand::SeedableRng;
use rand::rngs::SmallRng;
use scratch::Scratch;
use std::path::{Path, PathBuf};
use subgoal::agents::bc::{Bc, BcConfig};
use subgoal::agents::{Agent, AgentDims};
use subgoal::data::{Dataset, DatasetParts, Infos, Rows, d4rl};
use subgoal::nn::mlp::MlpConfig;
use subgoal::nn::normalizer::InputNormalizer;

/// The pid of a process that has exited (and been waited for).
fn dead_pid() -> u32 {
    // Every spawn waits for the HDF5 writes of the other tests: a child spawned while one has
    // its file open inherits the descriptor and its `flock` (`common/children.rs`), and the
    // dataset test could not reopen its file (`unable to lock file, errno = 11`, once in CI).
    let _spawn = children::spawning();
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let pid = child.id();
    child.wait().unwrap();
    pid
}

/// A live process other than this one, killed on drop.
struct Sleeper(std::process::Child);

impl Sleeper {
    fn new() -> Self {
        let _spawn = children::spawning();
        Self(
            std::process::Command::new("sleep")
                .arg("600")
                .spawn()
                .unwrap(),
        )
    }
}

impl Drop for Sleeper {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A planted temporary entry: a folder with a file in it, or a file.
fn plant(dir: &Path, name: &str, folder: bool) -> PathBuf {
    let p = dir.join(name);
    if folder {
        std::fs::create_dir_all(&p).unwrap();
        std::fs::write(p.join("replay.bin"), vec![0u8; 4096]).unwrap();
    } else {
        std::fs::write(&p, vec![0u8; 4096]).unwrap();
    }
    p
}

#[test]
fn a_checkpoint_write_removes_dead_writers_temp_folders_only() {
    let dir = Scratch::new("crash_cleanup", "checkpoint");
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    let (dead, me, sleeper) = (dead_pid(), std::process::id(), Sleeper::new());
    let live = sleeper.0.id();
    let stale = [
        plant(&run, &format!("..checkpoint.new.tmp-{dead}-0"), true),
        plant(&run, &format!("..checkpoint.new.old-{dead}-7"), true),
    ];
    let kept = [
        // Our own other write in flight, another live process's, another target's, and
        // names that are not a writer's temporary folder.
        plant(&run, &format!("..checkpoint.new.tmp-{me}-999"), true),
        plant(&run, &format!("..checkpoint.new.tmp-{live}-0"), true),
        plant(&run, &format!("..best.new.tmp-{dead}-0"), true),
        plant(&run, &format!("..checkpoint.new.tmp-{dead}-x"), true),
        plant(&run, "..checkpoint.new.tmp-", false),
    ];
    let dims = AgentDims {
        obs_dim: 3,
        act_dim: 2,
        goal_dim: 0,
    };
    let mut rng = SmallRng::seed_from_u64(1);
    let obs: Vec<f32> = (0..30)
        .map(|_| rand::Rng::random_range(&mut rng, -1.0..1.0))
        .collect();
    let norm = InputNormalizer::from_dataset(&obs, dims.obs_dim, None).unwrap();
    let agent = Bc::new(
        BcConfig {
            actor: MlpConfig::new(&[8]),
            ..BcConfig::default()
        },
        dims,
        norm,
        &Device::flex(),
    )
    .unwrap();
    let target = run.join(".checkpoint.new");
    agent.save(&target).unwrap();
    assert!(target.is_dir(), "the checkpoint was written");
    for p in &stale {
        assert!(
            !p.exists(),
            "{} (a dead pid's) was not removed",
            p.display()
        );
    }
    for p in &kept {
        assert!(p.exists(), "{} was removed", p.display());
    }
    // The write left none of its own.
    let ours = std::fs::read_dir(&run)
        .unwrap()
        .flatten()
        .filter(|e| {
            let n = e.file_name().into_string().unwrap();
            n.contains(&format!("-{me}-")) && !n.ends_with("-999")
        })
        .count();
    assert_eq!(ours, 0);
}

#[test]
fn a_dataset_write_removes_dead_writers_temp_files_only() {
    let dir = Scratch::new("crash_cleanup", "dataset");
    let path = dir.join("c1.hdf5");
    let (dead, sleeper) = (dead_pid(), Sleeper::new());
    let live = sleeper.0.id();
    let stale = plant(&dir, &format!("c1.hdf5.tmp{dead}"), false);
    let kept = [
        plant(&dir, &format!("c1.hdf5.tmp{live}"), false),
        plant(&dir, &format!("c2.hdf5.tmp{dead}"), false),
    ];
    let n = 4;
    let seq = |k: usize| (0..k).map(|i| i as f32 * 0.1).collect::<Vec<_>>();
    let ds = Dataset::new(DatasetParts {
        origin: PathBuf::from("<memory>"),
        observations: Rows::new(seq(n * 3), 3),
        actions: Rows::new(seq(n * 2), 2),
        rewards: seq(n),
        terminals: vec![false, false, false, true],
        timeouts: vec![false; n],
        next_observations: None,
        infos: Infos::default(),
        source: None,
    })
    .unwrap();
    let hdf5 = children::writing_hdf5();
    d4rl::save(&path, &ds, "t").unwrap();
    assert_eq!(d4rl::load(&path).unwrap().len(), n);
    drop(hdf5);
    assert!(
        !stale.exists(),
        "a dead pid's temporary dataset was not removed"
    );
    for p in &kept {
        assert!(p.exists(), "{} was removed", p.display());
    }
}

#[test]
fn a_report_write_removes_dead_writers_temp_files_only() {
    let dir = Scratch::new("crash_cleanup", "report");
    let path = dir.join("report.md");
    let (dead, me, sleeper) = (dead_pid(), std::process::id(), Sleeper::new());
    let live = sleeper.0.id();
    assert!(!subgoal::files::pid_alive(dead));
    assert!(subgoal::files::pid_alive(live) && subgoal::files::pid_alive(me));
    let stale = plant(&dir, &format!("report.md.tmp{dead}"), false);
    let kept = plant(&dir, &format!("report.md.tmp{live}"), false);
    subgoal::files::write_atomic(&path, b"# report\n").unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"# report\n");
    assert!(
        !stale.exists(),
        "a dead pid's temporary report was not removed"
    );
    assert!(kept.exists(), "a live pid's temporary report was removed");
}
