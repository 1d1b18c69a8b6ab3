//! The command line as a user meets it: argument checks, error wording and small output
//! details found by a walkthrough (negative numbers, wrong folders, flags named as flags).

#[allow(dead_code)] // only `spawning` is used here
#[path = "common/children.rs"]
mod children;
#[path = "common/cli.rs"]
mod cli;
#[path = "common/scratch.rs"]
mod scratch;

use scratch::Scratch;
use std::path::Path;

/// `subgoal ARGS`: (success, stdout, stderr).
fn subgoal(args: &[&str]) -> (bool, String, String) {
    let _children = children::spawning();
    cli::subgoal_in(None, args)
}

/// The stderr of a `subgoal ARGS` that must fail.
fn fails(args: &[&str]) -> String {
    let (ok, stdout, stderr) = subgoal(args);
    assert!(!ok, "{args:?} succeeded:\n{stdout}\n{stderr}");
    stderr
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn negative_numbers_reach_a_range_check_that_names_the_flag() {
    let dir = Scratch::new("cli", "negative");
    let out = dir.join("x.hdf5");
    for (args, flag) in [
        (
            vec!["collect", "--env", "maze2d-umaze", "--steps", "-5"],
            "--steps",
        ),
        (
            vec!["collect", "--env", "maze2d-umaze", "--steps", "0"],
            "--steps",
        ),
        (
            vec![
                "collect",
                "--env",
                "maze2d-umaze",
                "--steps",
                "5",
                "--seed",
                "-1",
            ],
            "--seed",
        ),
        (
            vec![
                "collect",
                "--env",
                "maze2d-umaze",
                "--steps",
                "5",
                "--noise",
                "-1",
            ],
            "--noise",
        ),
        (
            vec![
                "collect",
                "--env",
                "maze2d-umaze",
                "--steps",
                "5",
                "--noise=-1",
            ],
            "--noise",
        ),
        (
            vec![
                "collect",
                "--env",
                "maze2d-umaze",
                "--steps",
                "5",
                "--noise",
                "nan",
            ],
            "--noise",
        ),
        (vec!["demo", "--seed", "-1"], "--seed"),
        (vec!["tour", "--steps", "0"], "--steps"),
        (
            vec!["sweep", "run", "--spec", "x", "--out", "y", "--jobs", "-1"],
            "--jobs",
        ),
    ] {
        let mut args = args.clone();
        if args[0] == "collect" {
            args.extend(["--out", s(&out)]);
        }
        let err = fails(&args);
        assert!(
            !err.contains("unexpected argument") && err.contains(flag) && err.contains("expected"),
            "{args:?}: {err}"
        );
    }
    assert!(!out.exists());
    let err = fails(&["dataset", "filter", "--quantile", "1.5", "a.hdf5", "b.hdf5"]);
    assert!(
        err.contains("--quantile") && !err.contains("data config"),
        "{err}"
    );
}

#[test]
fn dataset_paths_that_are_missing_folders_or_the_input_are_said_plainly() {
    let dir = Scratch::new("cli", "dataset-paths");
    let missing = dir.join("nope.hdf5");
    let err = fails(&["dataset", "info", s(&missing)]);
    assert!(
        err.contains("does not exist") && !err.contains("`/`"),
        "{err}"
    );
    let err = fails(&["dataset", "info", s(&dir)]);
    assert!(
        err.contains("not a Minari dataset folder")
            && err.contains("data/metadata.json")
            && !err.contains("`/`"),
        "{err}"
    );

    // collect --out FOLDER: the folder is named first, --force or not.
    let folder = dir.join("data");
    std::fs::create_dir_all(&folder).unwrap();
    for force in [false, true] {
        let mut args = vec![
            "collect",
            "--env",
            "maze2d-umaze",
            "--steps",
            "5",
            "--out",
            s(&folder),
        ];
        if force {
            args.push("--force");
        }
        let err = fails(&args);
        assert!(
            err.contains("is a folder") && !err.contains("already exists"),
            "{err}"
        );
    }

    let err = fails(&[
        "collect",
        "--env",
        "antmaze-medium-diverse-v2",
        "--steps",
        "5",
        "--out",
        s(&dir.join("a.hdf5")),
    ]);
    // antmaze data needs the goal-reaching ant: the error says which policy to pass.
    assert!(
        err.contains("--policy") && err.contains("ant_reacher.toml"),
        "{err}"
    );
}

#[test]
fn dataset_filter_names_output_ends_its_lines_and_warns_when_it_keeps_everything() {
    let dir = Scratch::new("cli", "filter");
    let input = dir.join("m.hdf5");
    let (ok, _, err) = subgoal(&[
        "collect",
        "--env",
        "maze2d-umaze",
        "--steps",
        "600",
        "--out",
        s(&input),
    ]);
    assert!(ok, "{err}");
    // Into itself, under another spelling, with or without --force.
    let respelled = dir.join(".").join("m.hdf5");
    for extra in [None, Some("--force")] {
        let mut args = vec!["dataset", "filter", s(&input), s(&respelled)];
        args.extend(extra);
        let err = fails(&args);
        assert!(
            err.contains("OUTPUT")
                && err.contains("is the input file")
                && !err.contains("data config"),
            "{err}"
        );
    }
    // Quantile 0 keeps everything by definition: no warning.
    let output = dir.join("all.hdf5");
    let (ok, stdout, stderr) = subgoal(&[
        "dataset",
        "filter",
        "--quantile",
        "0",
        s(&input),
        s(&output),
    ]);
    assert!(ok, "{stderr}");
    assert!(
        stdout.ends_with(&format!("wrote {}\n", output.display())),
        "{stdout:?}"
    );
    assert!(!stderr.contains("warning"), "{stderr}");
    // A maze2d dataset's returns mostly tie at 0: quantile 0.1 keeps every episode.
    let output = dir.join("tenth.hdf5");
    let (ok, stdout, stderr) = subgoal(&[
        "dataset",
        "filter",
        "--quantile",
        "0.1",
        s(&input),
        s(&output),
    ]);
    assert!(ok, "{stderr}");
    // (seed 0: 13 episodes, most with return 0.)
    assert!(stdout.starts_with("kept 13 of 13 episodes"), "{stdout}");
    assert!(
        stderr.contains("warning: the filter kept all 13 episodes") && stderr.contains("ties"),
        "{stderr}"
    );
}

#[test]
fn tour_runs_the_steps_asked_for() {
    let dir = Scratch::new("cli", "tour");
    let (ok, stdout, stderr) = subgoal(&["tour", "--steps", "7", "--out", s(&dir)]);
    assert!(ok, "{stderr}");
    let hopper = stdout
        .lines()
        .find(|l| l.starts_with("hopper"))
        .unwrap_or_else(|| panic!("{stdout}"));
    assert_eq!(hopper.split_whitespace().nth(4), Some("7"), "{hopper}");
}

/// A fake `--seeds` member `seed-<s>/` with a checkpoint marker.
fn fake_member(dir: &Path, seed: u64) {
    let ck = dir.join(format!("seed-{seed}")).join("checkpoint");
    std::fs::create_dir_all(&ck).unwrap();
    std::fs::write(ck.join("train_state.json"), "{}").unwrap();
}

#[test]
fn run_folders_that_are_missing_seeds_or_sweeps_are_named() {
    let dir = Scratch::new("cli", "run-folders");
    let missing = dir.join("nope");
    let err = fails(&["train", "--resume", "--out", s(&missing)]);
    assert!(
        err.contains("does not exist") && !err.contains("train it first"),
        "{err}"
    );
    let err = fails(&["eval", "--run", s(&missing)]);
    assert!(
        err.contains("does not exist") && !err.contains("train it first"),
        "{err}"
    );

    let seeds = dir.join("iql-seeds");
    for seed in [0, 1, 2] {
        fake_member(&seeds, seed);
    }
    let err = fails(&["train", "--resume", "--out", s(&seeds)]);
    assert!(
        err.contains("--seeds 0..3 --resume") && !err.contains("without --resume"),
        "{err}"
    );

    let sweep = dir.join("sweep");
    std::fs::create_dir_all(sweep.join("trials").join("t000").join("run")).unwrap();
    std::fs::write(sweep.join("spec.toml"), "").unwrap();
    let err = fails(&["eval", "--run", s(&sweep)]);
    assert!(
        err.contains("sweep folder") && err.contains("trials/t000/run"),
        "{err}"
    );
}

#[test]
fn compare_reports_the_minimum_of_a_loss() {
    let dir = Scratch::new("cli", "compare");
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    let lines: Vec<String> = [(1, 5.0), (2, 1.5), (3, 2.5)]
        .iter()
        .map(|(step, loss)| format!(r#"{{"step":{step},"kind":"train","critic_loss":{loss}}}"#))
        .collect();
    std::fs::write(run.join("metrics.jsonl"), lines.join("\n") + "\n").unwrap();
    let (ok, stdout, stderr) = subgoal(&[
        "compare",
        "--run",
        &format!("a={}", run.display()),
        "--series",
        "train_critic_loss",
        "--out",
        s(&dir.join("c.png")),
    ]);
    assert!(ok, "{stderr}");
    let header = stdout.lines().next().unwrap();
    assert!(
        header.contains("min") && !header.contains("best"),
        "{stdout}"
    );
    let row = stdout.lines().find(|l| l.starts_with("a ")).unwrap();
    let cells: Vec<&str> = row.split_whitespace().collect();
    assert_eq!(&cells[cells.len() - 2..], ["2", "1.500"], "{stdout}");
}

/// A BC experiment on 300 collected maze2d-umaze rows in `dir`, with `train` as its [train]
/// section's keys: the config file.
fn tiny_bc(dir: &Path, train: &str) -> std::path::PathBuf {
    let data = dir.join("u.hdf5");
    let (ok, _, err) = subgoal(&[
        "collect",
        "--env",
        "maze2d-umaze",
        "--steps",
        "300",
        "--out",
        s(&data),
    ]);
    assert!(ok, "{err}");
    let cfg = dir.join("bc.toml");
    std::fs::write(
        &cfg,
        format!(
            "[env]\nname = \"maze2d-umaze\"\n[dataset]\npath = {:?}\n[agent]\nkind = \"bc\"\n\
             [train]\n{train}\n",
            data.display().to_string()
        ),
    )
    .unwrap();
    cfg
}

#[test]
fn eval_best_says_which_agent_it_loaded() {
    let dir = Scratch::new("cli", "eval-best");
    let cfg = tiny_bc(&dir, "steps = 20\neval_every = 10\neval_episodes = 1");
    let run = dir.join("run");
    let (ok, _, err) = subgoal(&["train", "--config", s(&cfg), "--out", s(&run)]);
    assert!(ok, "{err}");
    let best: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("best/best.json")).unwrap())
            .unwrap();
    let (ok, stdout, err) = subgoal(&["eval", "--run", s(&run), "--best", "--episodes", "1"]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains(&format!("best agent from step {}", best["step"])),
        "{stdout}"
    );
    // --paths draws the episodes over the maze; the traces behind it follow each episode.
    let png = dir.join("paths.png");
    let (ok, _, err) = subgoal(&[
        "eval",
        "--run",
        s(&run),
        "--episodes",
        "2",
        "--paths",
        s(&png),
    ]);
    assert!(ok, "{err}");
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let (report, traces) = subgoal::train::runner::eval_saved_traced(
        &run,
        subgoal::train::checkpoint::Saved::Last,
        Some(2),
        None,
    )
    .unwrap();
    assert_eq!(traces.len(), 2);
    let steps: usize = traces.iter().map(|t| t.xy.len() - 1).sum();
    assert_eq!(steps as f64 / 2.0, report.mean_length);
    // --video films episodes side by side, headless.
    let gif = dir.join("episodes.gif");
    let (ok, stdout, err) = subgoal(&[
        "eval",
        "--run",
        s(&run),
        "--episodes",
        "1",
        "--video",
        s(&gif),
        "--video-episodes",
        "2",
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("2 episodes side by side"), "{stdout}");
    assert_eq!(&std::fs::read(&gif).unwrap()[..6], b"GIF89a");
    let err = fails(&["eval", "--run", s(&run), "--video", s(&dir.join("x.avi"))]);
    assert!(err.contains(".gif or .mp4"), "{err}");
    for t in &traces {
        let last = t.xy.last().unwrap();
        assert_eq!(
            [last[0] as f32, last[1] as f32],
            [t.last_obs[0], t.last_obs[1]]
        );
    }
}

/// While one command holds a run folder (here this test, through the same lock), a second
/// `train --resume` or `sweep run` into it is refused before it writes anything; once the
/// holder lets go the folder is free again. A folder that does not exist yet has no lock.
#[test]
fn a_folder_in_use_by_another_command_is_refused() {
    use subgoal::train::lock::lock_folder;
    let dir = Scratch::new("cli", "lock");
    let run = dir.join("run");
    assert!(lock_folder(&run, "train").unwrap().is_none());
    std::fs::create_dir_all(&run).unwrap();
    let held = lock_folder(&run, "train").unwrap().expect("locked");
    let err = fails(&["train", "--out", s(&run), "--resume"]);
    assert!(
        err.contains("another subgoal command is using this folder"),
        "{err}"
    );
    let err = lock_folder(&run, "sweep run").unwrap_err().to_string();
    assert!(err.contains("sweep run: another"), "{err}");
    // Library callers are refused the same way: `train` and `train_seeds` take the lock.
    let opts = subgoal::train::TrainOptions {
        out: run.clone(),
        resume: true,
        quiet: true,
        ..Default::default()
    };
    for err in [
        subgoal::train::train(&opts).unwrap_err().to_string(),
        subgoal::train::members::train_seeds(&opts, &[0, 1])
            .unwrap_err()
            .to_string(),
    ] {
        assert!(
            err.contains("train: another subgoal command is using this folder"),
            "{err}"
        );
    }
    drop(held);
    let err = fails(&["train", "--out", s(&run), "--resume"]);
    assert!(!err.contains("another subgoal command"), "{err}");
    assert_eq!(
        std::fs::read_dir(&run).unwrap().count(),
        0,
        "nothing written"
    );
}

/// Off a terminal (here stderr is a pipe) training progress comes as plain lines on stdout:
/// the step count with its total, the rate and the ETA, no bar, no escape codes.
#[test]
fn training_off_a_terminal_logs_plain_progress_lines() {
    let dir = Scratch::new("cli", "plain-progress");
    let cfg = tiny_bc(
        &dir,
        "steps = 40\nlog_every = 10\neval_every = 40\neval_episodes = 1",
    );
    let _children = children::spawning();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"))
        .args(["train", "--config", s(&cfg), "--out", s(&dir.join("run"))])
        .env("SUBGOAL_PROGRESS_SECONDS", "0")
        .env_remove("SUBGOAL_PROGRESS")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().filter(|l| l.contains("/40 steps")).collect();
    assert!(!lines.is_empty(), "no progress line in:\n{stdout}");
    assert!(lines.iter().any(|l| l.contains("eta")), "{stdout}");
    assert!(!stdout.contains('\u{1b}') && !stdout.contains('\r') && !stdout.contains("[="));
}

/// `train --set` changes one setting of the saved config; with `--resume` it is refused
/// (the run keeps its config); a misspelt key fails before the run folder exists.
#[test]
fn train_set_changes_the_saved_config() {
    let dir = Scratch::new("cli", "train-set");
    let cfg = dir.join("bc.toml");
    std::fs::write(
        &cfg,
        "[env]\nname = \"maze2d-umaze\"\n[dataset]\ncollect = { steps = 300 }\n[agent]\n\
         kind = \"bc\"\n[train]\nsteps = 40\neval_every = 40\neval_episodes = 1\n",
    )
    .unwrap();
    let run = dir.join("run");
    let (ok, _, err) = subgoal(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&run),
        "--set",
        "train.steps=12",
        "--set",
        "train.batch_size=8",
    ]);
    assert!(ok, "{err}");
    let saved: toml::Table = std::fs::read_to_string(run.join("config.toml"))
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(saved["train"]["steps"].as_integer(), Some(12));
    assert_eq!(saved["train"]["batch_size"].as_integer(), Some(8));
    let err = fails(&[
        "train",
        "--out",
        s(&run),
        "--resume",
        "--set",
        "train.steps=20",
    ]);
    assert!(
        err.contains("--set train.steps=20") && err.contains("--resume"),
        "{err}"
    );
    let fresh = dir.join("fresh");
    let err = fails(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&fresh),
        "--set",
        "train.stesp=3",
    ]);
    assert!(err.contains("stesp"), "{err}");
    assert!(!fresh.exists());
}

/// Enumerated flags are checked by the parser: `--help` lists the choices, and a typo fails
/// before anything is created. Completion scripts come for bash, zsh and fish.
#[test]
fn enumerated_flags_list_their_choices_and_completions_are_printed() {
    let dir = Scratch::new("cli", "enums");
    let out = dir.join("never");
    for args in [
        &[
            "train",
            "--config",
            "x.toml",
            "--out",
            s(&out),
            "--device",
            "gpu",
        ][..],
        &["plan", "--run", s(&out), "--methods", "flat,hgoc"][..],
        &[
            "sweep",
            "run",
            "--spec",
            "x.toml",
            "--out",
            s(&out),
            "--backend",
            "slrum",
        ][..],
    ] {
        let err = fails(args);
        assert!(err.contains("possible values"), "{args:?}: {err}");
        assert!(!out.exists(), "{args:?} created its folder");
    }
    let (ok, help, _) = subgoal(&["train", "--help"]);
    assert!(ok && help.contains("cpu") && help.contains("wgpu") && help.contains("auto"));
    let (ok, help, _) = subgoal(&["plan", "--help"]);
    assert!(ok && help.contains("distance-higoc"), "{help}");
    for (shell, marker) in [
        ("bash", "_subgoal()"),
        ("zsh", "#compdef subgoal"),
        ("fish", "complete -c subgoal"),
    ] {
        let (ok, script, err) = subgoal(&["completions", shell]);
        assert!(ok, "{err}");
        assert!(
            script.contains(marker) && script.contains("train"),
            "{shell}: {script}"
        );
    }
}

/// `demo --set` is checked as a config file is, before anything is collected or trained.
#[test]
fn demo_set_is_checked_before_anything_runs() {
    let dir = Scratch::new("cli", "demo-set");
    let out = dir.join("demo");
    let err = fails(&[
        "demo",
        "--quick",
        "--out",
        s(&out),
        "--set",
        "train.stesp=5",
    ]);
    assert!(err.contains("stesp"), "{err}");
    assert!(!out.join("run").exists(), "nothing trained");
}
