//! The Slurm backend: the pending trials as one `sbatch` job array, tracked until it ends.
//!
//! `DIR/slurm/pending-<n>.txt` lists the pending trial ids at submission (one per line); array
//! task t runs ids `t·chunk .. (t+1)·chunk` of it one after another through
//! `subgoal sweep task --out DIR --list FILE --task t` (the same binary, so the cluster
//! needs nothing else installed). Each trial writes its own atomic result under DIR, which
//! must be on a filesystem every node sees. The job is tracked with `squeue` until no task is
//! left, and its tasks' final states are read from `sacct` where accounting is enabled.

use super::{Progress, Sweep};
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

fn slurm_err(message: String, fix: &str) -> Error {
    Error::Sweep {
        message,
        fix: fix.into(),
    }
}

fn run_cmd(cmd: &mut Command) -> Result<String> {
    let what = format!("{cmd:?}");
    let out = cmd.output().map_err(|e| {
        slurm_err(
            format!("cannot run {what}: {e}"),
            "install Slurm's client tools (Debian: slurm-client) or use --backend local",
        )
    })?;
    if !out.status.success() {
        return Err(slurm_err(
            format!(
                "{what} failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ),
            "check that slurmctld is reachable (`sinfo`) and the spec's [slurm] resources exist \
             (on one machine, `tools/slurm-local start` runs a local cluster), or use --backend local",
        ));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// The job script for `tasks` array tasks over the trial list `list`.
pub fn job_script(sweep: &Sweep, bin: &Path, list: &Path, tasks: usize) -> String {
    let s = &sweep.spec.spec.slurm;
    let dir = &sweep.dir;
    let mut lines = vec![
        "#!/bin/bash".to_string(),
        "#SBATCH --job-name=subgoal-sweep".into(),
        format!(
            "#SBATCH --array=0-{}{}",
            tasks.saturating_sub(1),
            if s.max_running > 0 {
                format!("%{}", s.max_running)
            } else {
                String::new()
            }
        ),
        format!("#SBATCH --cpus-per-task={}", s.cpus_per_task),
        format!("#SBATCH --time={}", s.time),
        format!("#SBATCH --output={}/slurm/logs/%A_%a.out", dir.display()),
    ];
    if let Some(p) = &s.partition {
        lines.push(format!("#SBATCH --partition={p}"));
    }
    if let Some(m) = &s.mem {
        lines.push(format!("#SBATCH --mem={m}"));
    }
    for e in &s.extra {
        lines.push(format!("#SBATCH {e}"));
    }
    lines.push(format!(
        "exec {} sweep task --out {} --list {} --task \"$SLURM_ARRAY_TASK_ID\"",
        bin.display(),
        dir.display(),
        list.display()
    ));
    lines.join("\n") + "\n"
}

/// Submits the pending trials and waits for the array to finish.
pub fn run_slurm(sweep: &Sweep, quiet: bool) -> Result<Progress> {
    let pending = sweep.pending();
    if pending.is_empty() {
        return Ok(sweep.progress());
    }
    let dir = std::fs::canonicalize(&sweep.dir).map_err(|source| Error::Io {
        path: sweep.dir.clone(),
        source,
    })?;
    let slurm_dir = dir.join("slurm");
    std::fs::create_dir_all(slurm_dir.join("logs")).map_err(|source| Error::Io {
        path: slurm_dir.clone(),
        source,
    })?;
    // Submission n of this sweep (1, 2, … across reruns): its list, script and logs.
    let n = (1..)
        .find(|i| !slurm_dir.join(format!("job-{i}.sbatch")).exists())
        .expect("a free number");
    let list = slurm_dir.join(format!("pending-{n}.txt"));
    let ids: Vec<&str> = pending
        .iter()
        .map(|&i| sweep.trials[i].id.as_str())
        .collect();
    crate::files::write_atomic(&list, (ids.join("\n") + "\n").as_bytes())?;
    let chunk = sweep.spec.spec.slurm.chunk.max(1);
    let tasks = pending.len().div_ceil(chunk);
    let bin = std::env::current_exe().map_err(|e| {
        slurm_err(
            format!("cannot find this binary: {e}"),
            "run subgoal from its installed path",
        )
    })?;
    let abs = sweep.moved_to(&dir);
    let script = slurm_dir.join(format!("job-{n}.sbatch"));
    crate::files::write_atomic(&script, job_script(&abs, &bin, &list, tasks).as_bytes())?;
    let out = run_cmd(Command::new("sbatch").arg("--parsable").arg(&script))?;
    let job = out.trim().split(';').next().unwrap_or("").to_string();
    if job.is_empty() {
        return Err(slurm_err(
            format!("sbatch printed no job id ({out:?})"),
            "check the Slurm installation",
        ));
    }
    if !quiet {
        eprintln!(
            "submitted job array {job}: {tasks} tasks for {} trials ({})",
            pending.len(),
            script.display()
        );
    }
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        crate::progress::new_bar(sweep.trials.len() as u64)
    };
    bar.set_style(crate::progress::sweep_style());
    loop {
        let queue = run_cmd(Command::new("squeue").args(["-h", "-j", &job, "-o", "%T"]))?;
        let states: Vec<&str> = queue
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect();
        let p = sweep.progress();
        bar.set_position((p.done + p.failed) as u64);
        bar.set_message(format!(
            "queued {} running {} failed {}",
            states.iter().filter(|s| **s == "PENDING").count(),
            states.iter().filter(|s| **s == "RUNNING").count(),
            p.failed
        ));
        if states.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_secs(2));
    }
    bar.finish_and_clear();
    // Accounting is optional on small clusters; report task failures where it is there.
    if let Ok(acct) =
        run_cmd(Command::new("sacct").args(["-n", "-P", "-j", &job, "-o", "JobID,State"]))
    {
        let bad: Vec<&str> = acct
            .lines()
            .filter(|l| !l.contains(".batch") && !l.contains("COMPLETED") && !l.trim().is_empty())
            .collect();
        if !bad.is_empty() && !quiet {
            eprintln!("tasks that did not complete: {}", bad.join(", "));
        }
    }
    Ok(sweep.progress())
}

/// One array task: runs its chunk of the trial list (the body of `subgoal sweep task`).
pub fn run_task(sweep: &Sweep, list: &Path, task: usize) -> Result<()> {
    let text = std::fs::read_to_string(list).map_err(|source| Error::Io {
        path: list.to_path_buf(),
        source,
    })?;
    let ids: Vec<&str> = text.lines().filter(|l| !l.is_empty()).collect();
    let chunk = sweep.spec.spec.slurm.chunk.max(1);
    let mine = ids.iter().skip(task * chunk).take(chunk);
    let plan_run = sweep.open_plan_run()?;
    let mut first_err = None;
    for id in mine {
        if crate::interrupt::requested() {
            return Err(crate::interrupt::stopped(
                format!("slurm task {task}: trial {id} and the ones after it did not start"),
                "`subgoal sweep run --backend slurm` with the same --spec and --out submits \
                 the trials left"
                    .into(),
            ));
        }
        let Some(i) = sweep.trials.iter().position(|t| t.id == *id) else {
            return Err(slurm_err(
                format!(
                    "trial {id} of {} is not in the sweep's spec",
                    list.display()
                ),
                "resubmit with `subgoal sweep run` after changing the spec",
            ));
        };
        if let Err(e) = sweep.run_trial(i, plan_run.as_ref()) {
            eprintln!("trial {id} failed: {e}");
            if matches!(e, crate::Error::Interrupted { .. }) {
                // Slurm's SIGTERM before a time limit or preemption: start no more trials.
                return Err(e);
            }
            first_err.get_or_insert(e);
        }
    }
    first_err.map_or(Ok(()), Err)
}

/// Whether `sbatch` and `squeue` are on the PATH.
pub fn available() -> bool {
    ["sbatch", "squeue"].iter().all(|c| {
        std::env::var_os("PATH")
            .is_some_and(|p| std::env::split_paths(&p).any(|d: PathBuf| d.join(c).is_file()))
    })
}
