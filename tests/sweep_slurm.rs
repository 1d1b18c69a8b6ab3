//! The Slurm backend end to end: a small sweep submitted as a job array to a running cluster
//! (CI starts a single-node one with `tools/slurm-local start`), waited for, and reported.
//! Where no cluster answers, the test says so and skips.

#[path = "common/scratch.rs"]
mod scratch;

use scratch::Scratch;
use subgoal::sweep::{Sweep, report};

fn cluster_up() -> Result<(), String> {
    if !subgoal::sweep::slurm::available() {
        return Err("sbatch/squeue are not on the PATH (install slurm-wlm)".into());
    }
    let out = std::process::Command::new("sinfo")
        .args(["-h", "-o", "%T"])
        .output()
        .map_err(|e| format!("sinfo: {e}"))?;
    let states = String::from_utf8_lossy(&out.stdout);
    if !out.status.success()
        || !states
            .lines()
            .any(|s| ["idle", "mixed", "allocated"].contains(&s.trim()))
    {
        return Err(format!(
            "no Slurm node is up (sinfo: {}{}); start one with `tools/slurm-local start`",
            states.trim(),
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    Ok(())
}

#[test]
fn a_sweep_runs_as_a_slurm_job_array() {
    if let Err(why) = cluster_up() {
        eprintln!("SKIPPED a_sweep_runs_as_a_slurm_job_array: {why}");
        return;
    }
    let dir = Scratch::new("sweep", "slurm");
    let base = dir.join("base.toml");
    std::fs::write(
        &base,
        r#"[env]
name = "maze2d-umaze"
[dataset]
collect = { steps = 1500, seed = 1 }
[agent]
kind = "bc"
[agent.config]
actor = { hidden = [8] }
[train]
steps = 20
batch_size = 16
log_every = 10
eval_every = 0
eval_episodes = 1
checkpoint_every = 20
"#,
    )
    .unwrap();
    let spec = dir.join("spec.toml");
    std::fs::write(
        &spec,
        format!(
            "base = {:?}\nmetric = \"score\"\nseeds = [0, 1]\n[axes]\n\"train.batch_size\" = [8, 16]\n[slurm]\ncpus_per_task = 1\nchunk = 2\ntime = \"00:10:00\"\n",
            base.display().to_string()
        ),
    )
    .unwrap();
    let out = dir.join("sweep");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"))
        .args(["sweep", "run", "--backend", "slurm", "--spec"])
        .arg(&spec)
        .arg("--out")
        .arg(&out)
        .status()
        .unwrap();
    assert!(
        status.success(),
        "subgoal sweep run --backend slurm: {status}"
    );
    let sweep = Sweep::open(&out).unwrap();
    let p = sweep.progress();
    assert_eq!((p.done, p.total), (4, 4), "{p:?}");
    // 4 trials in chunks of 2: a 2-task array, and each task wrote its log.
    let script = std::fs::read_to_string(out.join("slurm/job-1.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0-1"), "{script}");
    let logs = std::fs::read_dir(out.join("slurm/logs")).unwrap().count();
    assert_eq!(logs, 2);
    let r = report::build(&sweep);
    assert_eq!(r.rows.len(), 2);
    assert!(r.rows.iter().all(|row| row.seeds_done == 2));
    assert!(out.join("report.md").exists());
}
