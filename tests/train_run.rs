//! The training loop end to end on CPU: tiny nets, a small collected maze2d dataset.

use std::path::{Path, PathBuf};
use subgoal::Error;
use subgoal::train::checkpoint::{checkpoint_dir, load_state};
use subgoal::train::{TrainOptions, train};

/// A scratch folder, removed when the test passes (kept for inspection when it fails).
#[path = "common/children.rs"]
mod children;
#[path = "common/cli.rs"]
mod cli;
#[path = "common/follow.rs"]
mod follow;
#[path = "common/plots.rs"]
mod plots;
#[path = "common/scratch.rs"]
mod scratch;

use scratch::Scratch;

fn scratch(name: &str) -> Scratch {
    Scratch::new("train", name)
}

/// A small experiment: 2k collected maze2d-umaze rows, 16-wide nets, batch 32.
fn experiment(dir: &Path, agent: &str, dataset: &str, sampler: &str, steps: u64) -> PathBuf {
    let text = format!(
        r#"[env]
name = "maze2d-umaze"

[dataset]
{dataset}

[agent]
kind = "{agent}"
[agent.config.actor]
hidden = [16, 16]
{critic}

{sampler}

[train]
steps = {steps}
batch_size = 32
seed = 7
log_every = 5
eval_every = 10
eval_episodes = 2
eval_threads = 2
checkpoint_every = 10
"#,
        critic = match agent {
            "bc" => "",
            "iql" =>
                "[agent.config.critic]\nhidden = [16, 16]\n[agent.config.value]\nhidden = [16, 16]",
            "awr" => "[agent.config.value]\nhidden = [16, 16]",
            _ => "[agent.config.critic]\nhidden = [16, 16]",
        },
    );
    let path = dir.join(format!("{agent}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

const COLLECT: &str = "collect = { steps = 2000, seed = 1 }";

fn opts(config: &Path, out: &Path) -> TrainOptions {
    TrainOptions {
        config: Some(config.to_path_buf()),
        out: out.to_path_buf(),
        quiet: true,
        ..Default::default()
    }
}

/// The parameter norms of the agent in `run`'s checkpoint (equal norms: the same weights,
/// as far as tests need to tell runs apart).
fn norms(run: &Path) -> Vec<(&'static str, f32)> {
    subgoal::agents::registry::load_checkpoint(
        &run.join("checkpoint"),
        &burn::tensor::Device::flex(),
    )
    .unwrap()
    .param_norms()
}

/// `subgoal eval --run RUN --episodes N`, which must succeed; its stdout.
fn eval_cli(run: &Path, episodes: usize) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"))
        .args(["eval", "--episodes", &episodes.to_string(), "--run"])
        .arg(run)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn lines(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn short_run_writes_config_metrics_checkpoint_and_plots() {
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("short");
    let cfg = experiment(&dir, "iql", COLLECT, "", 20);
    let run = dir.join("run");
    let s = train(&opts(&cfg, &run)).unwrap();
    assert_eq!(s.step, 20);
    let resolved = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(
        resolved.contains("expectile"),
        "defaults resolved:\n{resolved}"
    );
    let ls = lines(&run);
    let train_steps: Vec<u64> = ls
        .iter()
        .filter(|l| l["kind"] == "train")
        .map(|l| l["step"].as_u64().unwrap())
        .collect();
    assert_eq!(train_steps, [5, 10, 15, 20]);
    for l in ls.iter().filter(|l| l["kind"] == "train") {
        for (k, v) in l.as_object().unwrap() {
            if let Some(x) = v.as_f64() {
                assert!(x.is_finite(), "{k} = {x}");
            }
        }
    }
    let evals: Vec<&serde_json::Value> = ls.iter().filter(|l| l["kind"] == "eval").collect();
    assert_eq!(evals.len(), 2);
    assert!(evals[0]["score_mean"].as_f64().unwrap().is_finite());
    assert!(evals[0]["success_rate"].as_f64().is_some());
    let ck = checkpoint_dir(&run).unwrap();
    assert_eq!(ck, run.join("checkpoint"));
    assert_eq!(load_state(&ck).unwrap().step, 20);
    assert!(ck.join("agent.json").exists());
    assert!(run.join("dataset.hdf5").exists());
    assert!(!s.plots.is_empty());
    for p in &s.plots {
        let bytes = std::fs::read(p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{}", p.display());
    }
    // One chart per logged series: every numeric train field of IQL's, and the eval score
    // (the run's wall-clock so far, `elapsed_s`, is a time stamp, not a series).
    let last = ls.iter().rev().find(|l| l["kind"] == "train").unwrap();
    assert!(last["elapsed_s"].as_f64().is_some_and(|e| e > 0.0));
    for (k, v) in last.as_object().unwrap() {
        if k != "step" && k != "elapsed_s" && v.is_number() {
            let chart = run.join(format!("plots/train_{k}.png"));
            assert!(s.plots.contains(&chart), "{} not drawn", chart.display());
        }
    }
    assert!(last.get("critic_loss").is_some() && last.get("value_loss").is_some());
    assert!(s.plots.contains(&run.join("plots/eval_score_mean.png")));
    // A second fresh run into the same folder is refused.
    let e = train(&opts(&cfg, &run)).unwrap_err();
    assert!(e.to_string().contains("--resume"), "{e}");
}

#[test]
fn goal_conditioned_run_evaluates_with_the_env_goal() {
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("goal");
    let sampler = "[sampler]\nkind = \"goal\"\n[sampler.goal]\nreward = { kind = \"sparse\", epsilon = 0.5 }\nnoisy = { eta = 0.0 }";
    let cfg = experiment(&dir, "td3_bc", COLLECT, sampler, 10);
    let run = dir.join("run");
    let s = train(&opts(&cfg, &run)).unwrap();
    let r = s.last_eval.unwrap();
    assert_eq!(r.episodes, 2);
    // A goal env's evaluation reports successes, a fraction of its episodes.
    let rate = r.success_rate.expect("a success rate for a goal env");
    assert!([0.0, 0.5, 1.0].contains(&rate), "{rate}");
}

/// Train lines and eval lines without the timing field.
fn comparable(ls: &[serde_json::Value]) -> Vec<serde_json::Value> {
    ls.iter()
        .map(|l| {
            let mut l = l.clone();
            // Wall-clock fields: measured again by each run.
            l.as_object_mut().unwrap().remove("steps_per_s");
            l.as_object_mut().unwrap().remove("elapsed_s");
            l
        })
        .collect()
}

fn resume_matches_an_uninterrupted_run(agent: &str) {
    resume_with_sampler_matches_an_uninterrupted_run(agent, "", agent);
}

/// As above, with `sampler` (a `[sampler]` section) in the config; `tag` names the scratch dir.
fn resume_with_sampler_matches_an_uninterrupted_run(agent: &str, sampler: &str, tag: &str) {
    let dir = scratch(&format!("resume-{tag}"));
    let cfg = experiment(&dir, agent, COLLECT, sampler, 20);
    let whole = dir.join("whole");
    train(&opts(&cfg, &whole)).unwrap();

    let part = dir.join("part");
    let s = train(&TrainOptions {
        stop_after: Some(10),
        ..opts(&cfg, &part)
    })
    .unwrap();
    assert_eq!(s.step, 10);
    let state = load_state(&part.join("checkpoint")).unwrap();
    assert_eq!(state.step, 10);
    assert!(state.optimizer_state, "Adam moments saved on CPU");
    let s = train(&TrainOptions {
        config: None,
        resume: true,
        ..opts(&cfg, &part)
    })
    .unwrap();
    assert_eq!((s.start_step, s.step), (10, 20));
    assert_eq!(load_state(&part.join("checkpoint")).unwrap().step, 20);

    let (a, b) = (lines(&whole), lines(&part));
    let steps = |kind: &str| -> Vec<u64> {
        b.iter()
            .filter(|l| l["kind"] == kind)
            .map(|l| l["step"].as_u64().unwrap())
            .collect()
    };
    assert_eq!(steps("train"), [5, 10, 15, 20], "each step logged once");
    assert_eq!(steps("eval"), [10, 20]);
    // Exact resume on CPU: same batches (sampler re-seeded from (seed, step)), same weights,
    // same Adam moments, so every metric after the stop is bit-identical too.
    assert_eq!(
        comparable(&a),
        comparable(&b),
        "{agent}: resumed run differs"
    );
    assert_eq!(norms(&whole), norms(&part));
}

#[test]
fn resume_bc_matches_an_uninterrupted_run() {
    let _hdf5 = children::writing_hdf5();
    resume_matches_an_uninterrupted_run("bc");
    // Control: without the saved Adam moments the resumed run does differ, so the check
    // above has teeth.
    let dir = scratch("resume-bc-control");
    let cfg = experiment(&dir, "bc", COLLECT, "", 20);
    let (whole, part) = (dir.join("whole"), dir.join("part"));
    train(&opts(&cfg, &whole)).unwrap();
    train(&TrainOptions {
        stop_after: Some(10),
        ..opts(&cfg, &part)
    })
    .unwrap();
    // A checkpoint without moments (as a wgpu run writes): the resume restarts them.
    std::fs::remove_file(part.join("checkpoint/policy.adam")).unwrap();
    let state_file = part.join("checkpoint/train_state.json");
    let mut state = load_state(&part.join("checkpoint")).unwrap();
    state.optimizer_state = false;
    std::fs::write(&state_file, serde_json::to_string(&state).unwrap()).unwrap();
    train(&TrainOptions {
        config: None,
        resume: true,
        ..opts(&cfg, &part)
    })
    .unwrap();
    assert_ne!(comparable(&lines(&whole)), comparable(&lines(&part)));
}

#[test]
fn resume_iql_matches_an_uninterrupted_run() {
    let _hdf5 = children::writing_hdf5();
    resume_matches_an_uninterrupted_run("iql");
}

#[test]
fn resume_with_goal_relabeling_matches_an_uninterrupted_run() {
    let _hdf5 = children::writing_hdf5();
    // Relabelled batches (future and random dataset goals) with either reward: the batch
    // stream after a resume is the one the uninterrupted run draws.
    for (tag, reward) in [
        ("goal-tdm", "{ kind = \"tdm\" }"),
        ("goal-sparse", "{ kind = \"sparse\", epsilon = 0.5 }"),
    ] {
        let sampler = format!(
            "[sampler]\nkind = \"goal\"\n[sampler.goal]\np_future = 0.8\np_random = 0.2\nreward = {reward}\nnoisy = {{ eta = 0.0 }}"
        );
        resume_with_sampler_matches_an_uninterrupted_run("iql", &sampler, tag);
    }
}

#[test]
fn resume_of_agents_that_draw_update_noise_matches_an_uninterrupted_run() {
    let _hdf5 = children::writing_hdf5();
    // Their update noise comes from (seed, step) streams; AWR also regresses on TD(λ)
    // returns, which the loop recomputes on resume from the V of the last refresh step.
    for agent in ["td3_bc", "cql", "bcq", "awr"] {
        resume_matches_an_uninterrupted_run(agent);
    }
}

/// The bytes of the files a resume may rewrite: `config.toml`, `metrics.jsonl` and the
/// checkpoint's `train_state.json`.
fn run_files(run: &Path) -> Vec<Vec<u8>> {
    [
        "config.toml",
        "metrics.jsonl",
        "checkpoint/train_state.json",
    ]
    .iter()
    .map(|f| std::fs::read(run.join(f)).unwrap())
    .collect()
}

#[test]
fn a_rejected_resume_leaves_the_run_untouched() {
    let dir = scratch("resume-rejected");
    let data = dir.join("data.hdf5");
    let run = dir.join("run");
    let resume = |steps| TrainOptions {
        config: None,
        resume: true,
        steps: Some(steps),
        ..opts(&data, &run)
    };
    {
        let _hdf5 = children::writing_hdf5();
        let bar = indicatif::ProgressBar::hidden();
        let umaze = subgoal::env::maze::MazeLayout::from_name("umaze").unwrap();
        let ds = subgoal::data::collect::collect_maze2d(umaze, 2000, 1, None, &bar).unwrap();
        subgoal::data::d4rl::save(&data, &ds, "test").unwrap();
        let path = format!("path = {:?}", data.display().to_string());
        let cfg = experiment(&dir, "bc", &path, "", 10);
        train(&opts(&cfg, &run)).unwrap();
        let before = run_files(&run);

        // A truncated network file.
        let net = run.join("checkpoint/policy.bpk");
        let bytes = std::fs::read(&net).unwrap();
        std::fs::write(&net, &bytes[..bytes.len() / 2]).unwrap();
        assert!(train(&resume(30)).is_err());
        assert_eq!(
            run_files(&run),
            before,
            "truncated policy.bpk: run rewritten"
        );
        std::fs::write(&net, &bytes).unwrap();

        // A missing dataset.
        let moved = dir.join("moved.hdf5");
        std::fs::rename(&data, &moved).unwrap();
        let e = train(&resume(30)).unwrap_err();
        assert!(e.to_string().contains("data.hdf5"), "{e}");
        assert_eq!(run_files(&run), before, "missing dataset: run rewritten");
        std::fs::rename(&moved, &data).unwrap();
    }
    {
        // `--device wgpu` where no adapter opens (the CLI with the Vulkan and EGL drivers
        // hidden).
        let _children = children::spawning();
        let before = run_files(&run);
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"))
            .args([
                "train", "--resume", "--device", "wgpu", "--steps", "30", "--out",
            ])
            .arg(&run)
            .env("VK_ICD_FILENAMES", "/nonexistent.json")
            .env("VK_DRIVER_FILES", "/nonexistent.json")
            .env("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent.json")
            .output()
            .unwrap();
        if out.status.success() {
            eprintln!("an adapter opened without Vulkan and EGL drivers: device case skipped");
        } else {
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert!(stderr.contains("wgpu"), "{stderr}");
            assert_eq!(run_files(&run), before, "no wgpu adapter: run rewritten");
        }
    }
}

/// A BC run of a million steps with no scheduled evaluation or checkpoint.
fn long_bc_config(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(experiment(dir, "bc", COLLECT, "", 1_000_000))
        .unwrap()
        .replace("eval_every = 10", "eval_every = 0")
        .replace("checkpoint_every = 10", "checkpoint_every = 1000000")
        .replace("log_every = 5", "log_every = 100");
    let cfg = dir.join("long.toml");
    std::fs::write(&cfg, text).unwrap();
    cfg
}

/// `subgoal train --config cfg --out out EXTRA`, Ctrl-C'd once `watch` (the run folder, or
/// a member's) has logged step 200; its exit status and stderr.
fn interrupt_train(
    dir: &Path,
    cfg: &Path,
    out: &Path,
    extra: &[&str],
    watch: &Path,
) -> (std::process::ExitStatus, String) {
    let _children = children::spawning();
    let mut args = vec![
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    children::interrupt_when(
        &args,
        &dir.join("stderr.txt"),
        || children::trained_to(watch, 200),
        std::time::Duration::from_secs(300),
    )
}

#[test]
fn ctrl_c_checkpoints_its_step_and_the_resume_continues_exactly() {
    // A long run under the CLI, Ctrl-C'd once it has trained 200 steps: it exits 130 saying
    // how to resume, with a checkpoint of the very step it stopped at (none was scheduled)
    // and that step logged; resumed for 10 more steps it equals a run never stopped.
    let dir = scratch("interrupt");
    let cfg = long_bc_config(&dir);
    let run = dir.join("run");
    let (status, stderr) = interrupt_train(&dir, &cfg, &run, &[], &run);
    assert_eq!(status.code(), Some(130), "{stderr}");
    assert!(
        stderr.contains("interrupted") && stderr.contains("--resume"),
        "{stderr}"
    );
    let stopped = load_state(&run.join("checkpoint")).unwrap().step;
    assert!((200..1_000_000).contains(&stopped), "{stopped}");
    let l = lines(&run);
    let last = l.iter().rev().find(|l| l["kind"] == "train").unwrap();
    assert_eq!(
        last["step"].as_u64(),
        Some(stopped),
        "the stop step is logged"
    );
    assert!(
        l.iter().all(|l| l["kind"] != "eval"),
        "no evaluation on Ctrl-C"
    );

    let _hdf5 = children::writing_hdf5();
    let resumed = train(&TrainOptions {
        config: None,
        resume: true,
        steps: Some(stopped + 10),
        ..opts(&cfg, &run)
    })
    .unwrap();
    assert_eq!((resumed.start_step, resumed.step), (stopped, stopped + 10));
    let whole = dir.join("whole");
    train(&TrainOptions {
        steps: Some(stopped + 10),
        ..opts(&cfg, &whole)
    })
    .unwrap();
    assert_eq!(
        norms(&run),
        norms(&whole),
        "the resumed run is the unstopped one"
    );
}

#[test]
fn ctrl_c_checkpoints_every_member_of_a_seeds_run() {
    // `--seeds 3,4` Ctrl-C'd: both members keep a checkpoint of the same step, the message
    // gives the resume command with the seeds, and that command goes on from there.
    use subgoal::train::members::{member_dir, train_seeds};
    let dir = scratch("interrupt-seeds");
    let cfg = long_bc_config(&dir);
    let out = dir.join("seeds");
    let (status, stderr) =
        interrupt_train(&dir, &cfg, &out, &["--seeds", "3,4"], &member_dir(&out, 3));
    assert_eq!(status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("--seeds 3,4 --resume"), "{stderr}");
    let step = |seed| {
        load_state(&member_dir(&out, seed).join("checkpoint"))
            .unwrap()
            .step
    };
    let stopped = step(3);
    assert!(stopped >= 200, "{stopped}");
    assert_eq!(step(4), stopped, "every member stopped at one step");

    let _hdf5 = children::writing_hdf5();
    let resumed = train_seeds(
        &TrainOptions {
            config: None,
            resume: true,
            steps: Some(stopped + 10),
            ..opts(&cfg, &out)
        },
        &[3, 4],
    )
    .unwrap();
    for s in resumed {
        assert_eq!((s.start_step, s.step), (stopped, stopped + 10));
    }
}

#[test]
fn resume_to_at_most_the_checkpoint_step_trains_nothing() {
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("resume-steps");
    let cfg = experiment(&dir, "bc", COLLECT, "", 10);
    let run = dir.join("run");
    train(&opts(&cfg, &run)).unwrap();
    let before = run_files(&run);
    let resume = |steps| TrainOptions {
        config: None,
        resume: true,
        steps: Some(steps),
        ..opts(&cfg, &run)
    };
    let e = train(&resume(5)).unwrap_err();
    assert!(matches!(e, Error::Resume { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("step 10") && msg.contains("--steps greater than 10"),
        "{msg}"
    );
    assert_eq!(run_files(&run), before, "--steps 5: run rewritten");
    let s = train(&resume(10)).unwrap();
    assert_eq!((s.start_step, s.step), (10, 10));
    assert_eq!(run_files(&run), before, "--steps 10: run rewritten");
}

#[test]
fn resume_without_the_saved_adam_moments_is_an_error() {
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("resume-no-adam");
    let cfg = experiment(&dir, "iql", COLLECT, "", 20);
    let run = dir.join("run");
    train(&TrainOptions {
        stop_after: Some(10),
        ..opts(&cfg, &run)
    })
    .unwrap();
    assert!(load_state(&run.join("checkpoint")).unwrap().optimizer_state);
    let before = run_files(&run);
    let moments = run.join("checkpoint/value.adam");
    std::fs::remove_file(&moments).unwrap();
    let e = train(&TrainOptions {
        config: None,
        resume: true,
        ..opts(&cfg, &run)
    })
    .unwrap_err();
    match &e {
        Error::Resume { path, key, .. } => {
            assert_eq!(path, &moments, "{e}");
            assert_eq!(key, "optimizer_state");
        }
        other => panic!("expected Resume, got {other}"),
    }
    let msg = e.to_string();
    assert!(
        msg.contains("value.adam") && msg.contains("restore"),
        "{msg}"
    );
    assert!(!msg.contains("target_critic"), "{msg}");
    assert_eq!(run_files(&run), before, "run rewritten");
}

#[test]
fn eval_of_a_seeds_run_reports_every_member_and_the_spread_over_seeds() {
    use subgoal::train::members::{member_dir, train_seeds};
    let dir = scratch("eval-seeds");
    let cfg = experiment(&dir, "bc", COLLECT, "", 10);
    let out = dir.join("seeds");
    {
        let _hdf5 = children::writing_hdf5();
        train_seeds(&opts(&cfg, &out), &[4, 3]).unwrap();
    }
    let r = subgoal::train::runner::eval_seeds(&out, Default::default(), Some(2), None).unwrap();
    let seeds: Vec<u64> = r.members.iter().map(|(s, _)| *s).collect();
    assert_eq!(seeds, [3, 4], "by seed");
    for (seed, report) in &r.members {
        let alone = subgoal::train::eval_run(&member_dir(&out, *seed), Some(2), None).unwrap();
        assert_eq!(*report, alone, "seed {seed}: as evaluated alone");
    }
    // Mean and population std over the two seeds' mean returns, by hand.
    let (a, b) = (r.members[0].1.return_mean, r.members[1].1.return_mean);
    let (m, sd) = r.return_over_seeds;
    assert!((m - (a + b) / 2.0).abs() < 1e-9 && (sd - (a - b).abs() / 2.0).abs() < 1e-9);
    assert!(r.score_over_seeds.is_some() && r.success_over_seeds.is_some());
    let table = r.table().render();
    assert!(table.contains("2 seeds"), "{table}");
    // eval_run on the parent names both ways out.
    let e = subgoal::train::eval_run(&out, None, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("2 member runs") && e.contains("seed-3"), "{e}");
    // The CLI evaluates the parent as a seeds run.
    let _children = children::spawning();
    let stdout = eval_cli(&out, 2);
    assert!(
        stdout.contains("2 seeds") && stdout.contains("return_over_seeds"),
        "{stdout}"
    );
}

#[test]
fn seeds_are_capped_per_run() {
    use subgoal::train::members::{MAX_MEMBERS, parse_seeds};
    assert_eq!(
        parse_seeds(&format!("0..{MAX_MEMBERS}")).unwrap().len(),
        MAX_MEMBERS
    );
    for bad in [
        "0..100000".to_string(),
        format!("0..={MAX_MEMBERS}"),
        "0..18446744073709551615".to_string(),
        (0..=MAX_MEMBERS)
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
            .join(","),
    ] {
        let e = parse_seeds(&bad).unwrap_err();
        assert!(e.contains("at most 1024") && e.contains("split"), "{e}");
    }
}

#[test]
fn resume_without_a_checkpoint_is_an_error() {
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("resume-none");
    let cfg = experiment(&dir, "bc", COLLECT, "", 20);
    let e = train(&TrainOptions {
        resume: true,
        ..opts(&cfg, &dir.join("none"))
    })
    .unwrap_err();
    assert!(e.to_string().contains("no checkpoint"), "{e}");
}

#[test]
fn nan_guard_stops_and_keeps_the_last_good_checkpoint() {
    let _hdf5 = children::writing_hdf5();
    use subgoal::data::{Dataset, d4rl};
    let dir = scratch("nan");
    // A good dataset file, trained on for 10 steps (checkpoint at 10) …
    let data = dir.join("data.hdf5");
    let bar = indicatif::ProgressBar::hidden();
    let ds = subgoal::data::collect::collect_maze2d(
        subgoal::env::maze::MazeLayout::from_name("umaze").unwrap(),
        2000,
        1,
        None,
        &bar,
    )
    .unwrap();
    d4rl::save(&data, &ds, "test").unwrap();
    let cfg = experiment(
        &dir,
        "td3_bc",
        &format!("path = {:?}", data.display().to_string()),
        "",
        10,
    );
    let run = dir.join("run");
    train(&opts(&cfg, &run)).unwrap();
    // … then replaced by one with absurd rewards, and the run resumed.
    let mut parts = ds.into_parts();
    parts.rewards.iter_mut().for_each(|r| *r = 3e38);
    d4rl::save(&data, &Dataset::new(parts).unwrap(), "test").unwrap();
    let e = train(&TrainOptions {
        config: None,
        resume: true,
        steps: Some(30),
        ..opts(&cfg, &run)
    })
    .unwrap_err();
    let msg = e.to_string();
    match &e {
        Error::NonFinite {
            metric,
            step,
            checkpoint,
            ..
        } => {
            assert_eq!(*step, 15, "{msg}");
            assert!(!metric.is_empty());
            assert_eq!(
                checkpoint.as_deref(),
                Some(run.join("checkpoint").as_path())
            );
        }
        other => panic!("expected NonFinite, got {other}"),
    }
    assert!(
        msg.contains("step 15") && msg.contains("not finite"),
        "{msg}"
    );
    assert_eq!(
        load_state(&run.join("checkpoint")).unwrap().step,
        10,
        "last good checkpoint kept"
    );
}

#[test]
fn eval_cli_prints_table_and_json() {
    let _children = children::spawning();
    let dir = scratch("eval");
    let cfg = experiment(&dir, "bc", COLLECT, "", 10);
    let run = dir.join("run");
    train(&opts(&cfg, &run)).unwrap();
    let stdout = eval_cli(&run, 3);
    assert!(
        stdout.contains("score") && stdout.contains("maze2d-umaze"),
        "{stdout}"
    );
    let json: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(json["episodes"], 3);
    assert!(json["score_mean"].as_f64().unwrap().is_finite());
}

#[test]
fn collect_rolls_out_a_trained_policy() {
    let _children = children::spawning();
    let dir = scratch("collect-policy");
    let cfg = experiment(&dir, "bc", COLLECT, "", 10);
    let run = dir.join("run");
    train(&opts(&cfg, &run)).unwrap();
    let out = dir.join("rollouts.hdf5");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"))
        .args([
            "collect",
            "--env",
            "maze2d-umaze",
            "--steps",
            "150",
            "--seed",
            "3",
            "--policy",
        ])
        .arg(&run)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let ds = subgoal::data::d4rl::load(&out).unwrap();
    assert_eq!(ds.len(), 150);
    // Every action is the checkpoint's deterministic action for that row's observation.
    let device = subgoal::nn::device::ChosenDevice::cpu("test").device;
    let agent = subgoal::agents::registry::load_checkpoint(&checkpoint_dir(&run).unwrap(), &device)
        .unwrap();
    for t in [0, 77, 149] {
        let a = agent.act(ds.obs(t), None, true).unwrap();
        assert_eq!(a.as_slice(), ds.action(t), "row {t}");
    }
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_subgoal"))
        .args(["collect", "--env", "hopper", "--steps", "5", "--policy"])
        .arg(&run)
        .arg("--out")
        .arg(dir.join("x.hdf5"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr)
            .contains("the agent takes 4-dim observations, hopper's are 11; fix:"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

/// `train --seeds`: one batched model, one run folder per seed, each following the run that
/// seed would give alone; resumable exactly; clear errors where it does not apply.
#[test]
fn seeds_train_as_one_batched_model_and_follow_separate_runs() {
    let _hdf5 = children::writing_hdf5();
    use subgoal::train::members::{member_dir, parse_seeds, train_seeds};
    assert_eq!(parse_seeds("3..5").unwrap(), [3, 4]);
    assert_eq!(parse_seeds("0..=2").unwrap(), [0, 1, 2]);
    assert_eq!(parse_seeds("4,9").unwrap(), [4, 9]);
    for bad in ["", "2..2", "a..3", "1,1"] {
        assert!(parse_seeds(bad).is_err(), "{bad:?}");
    }

    let dir = scratch("seeds");
    let seeds = [3u64, 4];
    // Bootstrap-AWR refreshes each member's returns from its own V every 7 updates.
    let bootstrap =
        "[agent.config]\nbootstrap_w = 0.5\nreturns_refresh_every = 7\n[agent.config.value]";
    for (kind, variant) in [
        ("td3_bc", ""),
        ("iql", ""),
        ("bc", ""),
        ("awr", ""),
        ("awr", "-bootstrap"),
        ("cql", ""),
        ("bcq", ""),
    ] {
        let mut cfg = experiment(&dir, kind, COLLECT, "", 20);
        let kind = format!("{kind}{variant}");
        if !variant.is_empty() {
            let text = std::fs::read_to_string(&cfg).unwrap();
            cfg = dir.join(format!("{kind}.toml"));
            std::fs::write(&cfg, text.replace("[agent.config.value]", bootstrap)).unwrap();
        }
        let batched = dir.join(format!("batched-{kind}"));
        let summaries = train_seeds(&opts(&cfg, &batched), &seeds).unwrap();
        assert_eq!(summaries.len(), 2);
        // The folder's own plots: the mean over the members of every series they draw.
        let root = plots::pngs(&batched.join("plots"));
        assert!(!root.is_empty(), "{kind}: no plots over the seeds");
        assert_eq!(
            root,
            plots::pngs(&member_dir(&batched, seeds[0]).join("plots")),
            "{kind}"
        );
        for (s, &seed) in summaries.iter().zip(&seeds) {
            let run = member_dir(&batched, seed);
            assert_eq!(s.run, run);
            assert_eq!(s.step, 20);
            assert!(run.join("checkpoint/agent.json").exists());
            assert!(!s.plots.is_empty());
            let text = std::fs::read_to_string(run.join("config.toml")).unwrap();
            assert!(text.contains(&format!("seed = {seed}")), "{text}");

            // The same experiment trained alone with this seed.
            let alone_cfg = dir.join(format!("alone-{kind}-{seed}.toml"));
            let original = std::fs::read_to_string(&cfg).unwrap();
            std::fs::write(
                &alone_cfg,
                original.replace("seed = 7", &format!("seed = {seed}")),
            )
            .unwrap();
            let alone = dir.join(format!("alone-{kind}-{seed}"));
            train(&opts(&alone_cfg, &alone)).unwrap();
            // Train metrics and evaluations (the member's own seed's episodes) alike.
            follow::assert_follows(&lines(&alone), &lines(&run), &format!("{kind} seed {seed}"));
        }
    }
    let cfg = experiment(&dir, "iql", COLLECT, "", 20);
    let batched = dir.join("batched-iql");
    // The members are different agents.
    let (l3, l4) = (
        lines(&member_dir(&batched, 3)),
        lines(&member_dir(&batched, 4)),
    );
    assert_ne!(comparable(&l3), comparable(&l4));

    // Stopped at 10 and resumed: exactly the uninterrupted batched run.
    let part = dir.join("part");
    train_seeds(
        &TrainOptions {
            stop_after: Some(10),
            ..opts(&cfg, &part)
        },
        &seeds,
    )
    .unwrap();
    let resumed = train_seeds(
        &TrainOptions {
            config: None,
            resume: true,
            ..opts(&cfg, &part)
        },
        &seeds,
    )
    .unwrap();
    assert_eq!((resumed[0].start_step, resumed[0].step), (10, 20));
    for &seed in &seeds {
        assert_eq!(
            comparable(&lines(&member_dir(&part, seed))),
            comparable(&lines(&member_dir(&batched, seed))),
            "seed {seed}: the resumed batched run differs"
        );
    }

    // Errors that say what to do.
    let e = subgoal::train::eval_run(&part, Some(1), None).unwrap_err();
    let first = member_dir(&part, seeds[0]);
    assert!(
        e.to_string()
            .contains(&format!("--run {}", first.display())),
        "eval of the parent folder points at a member: {e}"
    );
    let e = train_seeds(&opts(&cfg, &part), &seeds).unwrap_err();
    assert!(e.to_string().contains("--resume"), "{e}");
    let e = train_seeds(
        &TrainOptions {
            config: None,
            resume: true,
            ..opts(&cfg, &part)
        },
        &[3, 5],
    )
    .unwrap_err();
    assert!(e.to_string().contains("no checkpoint"), "{e}");
    let td3 = experiment(&dir, "td3", COLLECT, "", 20);
    let e = train_seeds(&opts(&td3, &dir.join("td3")), &seeds).unwrap_err();
    assert!(e.to_string().contains("no batched form"), "{e}");
}

/// `subgoal eval ARGS…` on `run`: its exit status, stdout and stderr.
fn eval_with(run: &Path, args: &[&str]) -> (bool, String, String) {
    let run = run.to_str().unwrap();
    let all: Vec<&str> = ["eval"]
        .into_iter()
        .chain(args.iter().copied())
        .chain(["--run", run])
        .collect();
    cli::subgoal_in(None, &all)
}

#[test]
fn the_best_evaluations_agent_is_kept_and_evaluates_to_its_score() {
    let _children = children::spawning();
    let dir = scratch("best");
    let text = std::fs::read_to_string(experiment(&dir, "bc", COLLECT, "", 200))
        .unwrap()
        .replace("eval_every = 10", "eval_every = 20")
        .replace("eval_episodes = 2", "eval_episodes = 4");
    let cfg = dir.join("best.toml");
    std::fs::write(&cfg, &text).unwrap();
    let run = dir.join("run");
    let summary = train(&opts(&cfg, &run)).unwrap();
    // The first evaluation of the highest score (a later tie does not replace it).
    let evals: Vec<(u64, f64)> = lines(&run)
        .iter()
        .filter(|v| v["kind"] == "eval")
        .map(|v| {
            (
                v["step"].as_u64().unwrap(),
                v["score_mean"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(evals.len(), 10, "{evals:?}");
    let top = evals.iter().map(|e| e.1).fold(f64::MIN, f64::max);
    let first_top = evals.iter().find(|e| e.1 == top).unwrap();
    let best = subgoal::train::checkpoint::load_best(&run.join("best")).unwrap();
    assert_eq!((best.step, best.score), *first_top, "{evals:?}");
    assert_eq!(summary.best_score, Some(top));
    // It is that step's agent: evaluated again (the same fixed episodes) it scores the same,
    // from the library and the CLI; the last checkpoint is another agent unless the best
    // came last.
    let again = subgoal::train::runner::eval_saved(
        &run,
        subgoal::train::checkpoint::Saved::Best,
        None,
        None,
    )
    .unwrap();
    assert_eq!(again.score_mean, Some(best.score));
    let (ok, stdout, stderr) = eval_with(&run, &["--best"]);
    assert!(ok, "{stderr}");
    let json: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(json["score_mean"].as_f64(), Some(best.score));
    let best_norms = subgoal::agents::registry::load_checkpoint(
        &run.join("best"),
        &burn::tensor::Device::flex(),
    )
    .unwrap()
    .param_norms();
    assert_eq!(best_norms != norms(&run), best.step != 200, "{evals:?}");

    // Stopped at 100 and resumed: the best agent is the unstopped run's. One saved after the
    // checkpoint (a crash lost the steps between) stays until a better one replaces it; a
    // fresh run in the folder starts without an earlier run's.
    let stopped = dir.join("stopped");
    train(&TrainOptions {
        stop_after: Some(100),
        ..opts(&cfg, &stopped)
    })
    .unwrap();
    train(&TrainOptions {
        resume: true,
        ..opts(&cfg, &stopped)
    })
    .unwrap();
    let resumed = subgoal::train::checkpoint::load_best(&stopped.join("best")).unwrap();
    assert_eq!(resumed, best);
    let crashed = dir.join("crashed");
    train(&TrainOptions {
        stop_after: Some(20),
        ..opts(&cfg, &crashed)
    })
    .unwrap();
    let kept = subgoal::train::checkpoint::BestState {
        step: 150,
        score: 1e9,
    };
    std::fs::write(
        crashed.join("best/best.json"),
        serde_json::to_string(&kept).unwrap(),
    )
    .unwrap();
    let summary = train(&TrainOptions {
        resume: true,
        ..opts(&cfg, &crashed)
    })
    .unwrap();
    assert_eq!(summary.best_score, Some(1e9));
    assert_eq!(
        subgoal::train::checkpoint::load_best(&crashed.join("best")).unwrap(),
        kept
    );
    // Switched off: no best/ (a fresh run also removes an earlier run's), and `eval --best`
    // says why.
    let off = dir.join("off.toml");
    std::fs::write(
        &off,
        text.replace(
            "checkpoint_every = 10",
            "checkpoint_every = 10\nkeep_best = false",
        ),
    )
    .unwrap();
    std::fs::remove_dir_all(crashed.join("checkpoint")).unwrap();
    train(&TrainOptions {
        steps: Some(10),
        ..opts(&off, &crashed)
    })
    .unwrap();
    assert!(
        !crashed.join("best").exists(),
        "an earlier run's best agent"
    );
    let run_off = dir.join("run-off");
    train(&TrainOptions {
        steps: Some(40),
        ..opts(&off, &run_off)
    })
    .unwrap();
    assert!(!run_off.join("best").exists());
    let (ok, _, stderr) = eval_with(&run_off, &["--best"]);
    assert!(!ok && stderr.contains("keep_best"), "{stderr}");
}

/// `subgoal train ARGS` run in `cwd`: (success, stdout, stderr).
fn train_cli(cwd: &Path, args: &[&str]) -> (bool, String, String) {
    let all: Vec<&str> = ["train"].into_iter().chain(args.iter().copied()).collect();
    cli::subgoal_in(Some(cwd), &all)
}

#[test]
fn a_missing_dataset_is_refused_before_the_device_line_and_the_run_folder() {
    let dir = scratch("no-dataset");
    let cfg = experiment(&dir, "bc", "path = \"data/hopper-medium-v2.hdf5\"", "", 20);
    let line = std::fs::read_to_string(&cfg)
        .unwrap()
        .lines()
        .position(|l| l.starts_with("path ="))
        .unwrap()
        + 1;
    for extra in [&[][..], &["--seeds", "0,1"][..]] {
        let mut args = vec!["--config", "bc.toml", "--out", "runs/x"];
        args.extend_from_slice(extra);
        let (ok, _, stderr) = train_cli(&dir, &args);
        assert!(!ok, "{stderr}");
        for want in [
            format!("bc.toml:{line}: `dataset.path` = data/hopper-medium-v2.hdf5"),
            "relative path is taken from the current folder".into(),
            "fix: make it with `subgoal collect --env maze2d-umaze".into(),
            "D4RL".into(),
        ] {
            assert!(stderr.contains(&want), "{want}: {stderr}");
        }
        assert!(!stderr.contains("[train] device"), "{stderr}");
        assert!(!dir.join("runs").exists(), "no --out folder made");
    }
}

#[test]
fn an_early_error_leaves_no_empty_run_folder() {
    // The dataset exists but does not load: the error comes after the folder was made, and
    // the folder goes again (its parents too).
    let dir = scratch("early-error");
    std::fs::write(dir.join("bad.hdf5"), b"not an hdf5 file").unwrap();
    let bad = format!("path = {:?}", dir.join("bad.hdf5").display().to_string());
    let cfg = experiment(&dir, "bc", &bad, "", 20);
    let run = dir.join("runs").join("x");
    assert!(train(&opts(&cfg, &run)).is_err());
    assert!(!dir.join("runs").exists(), "an empty folder was left");
    // A folder that was there before stays.
    std::fs::create_dir_all(&run).unwrap();
    assert!(train(&opts(&cfg, &run)).is_err());
    assert!(run.exists());
}

/// An online TD3 config on inverted-pendulum with tiny nets; `online` goes into [online].
fn online_experiment(dir: &Path, online: &str, steps: u64) -> PathBuf {
    let text = format!(
        "[env]\nname = \"inverted-pendulum\"\n\n[online]\nalgorithm = \"td3\"\n{online}\n\n\
         [online.td3]\nactor = {{ hidden = [8] }}\ncritic = {{ hidden = [8] }}\n\n\
         [train]\nsteps = {steps}\nbatch_size = 16\neval_every = 0\neval_episodes = 1\n"
    );
    let path = dir.join("td3.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_missing_init_from_run_names_the_key_and_line() {
    let dir = scratch("init-from");
    let cfg = online_experiment(&dir, "warmup = 100\ninit_from = \"runs/hopper/nope\"", 500);
    let run = dir.join("run");
    let e = train(&opts(&cfg, &run)).unwrap_err();
    assert!(matches!(e, Error::Config { line: Some(7), .. }), "{e}");
    let msg = e.to_string();
    for want in [
        "td3.toml:7",
        "`online.init_from` = runs/hopper/nope: no such folder",
        "current folder",
        "fix: give the run folder (`--out`) of a finished `subgoal train` TD3 run",
    ] {
        assert!(msg.contains(want), "{want}: {msg}");
    }
    // A folder that is not a run.
    std::fs::create_dir_all(dir.join("empty")).unwrap();
    let from = format!("init_from = {:?}", dir.join("empty").display().to_string());
    let cfg = online_experiment(&dir, &format!("warmup = 100\n{from}"), 500);
    let msg = train(&opts(&cfg, &run)).unwrap_err().to_string();
    assert!(msg.contains("not a run folder"), "{msg}");
    assert!(!run.exists());
}

#[test]
fn steps_flag_not_above_the_warmup_is_refused() {
    let dir = scratch("steps-warmup");
    let cfg = online_experiment(&dir, "warmup = 100", 500);
    let run = dir.join("run");
    let e = train(&TrainOptions {
        steps: Some(100),
        ..opts(&cfg, &run)
    })
    .unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains(
            "td3.toml:6: --steps 100 (for `train.steps`) is not above `online.warmup` = 100"
        ),
        "{msg}"
    );
    assert!(!run.exists());
    // The same file with more steps than its warm-up trains, and updates.
    let s = train(&TrainOptions {
        steps: Some(150),
        ..opts(&cfg, &run)
    })
    .unwrap();
    assert_eq!(s.step, 150);
    let timing: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("timing.json")).unwrap()).unwrap();
    assert!(timing["updates"].as_u64().unwrap() > 0, "{timing}");
}

/// A stop between the members' checkpoint commits of a `--seeds` run (member 3 at the new
/// step, member 4 with it only staged) resumes from the new step: the staged checkpoint is
/// committed first. Without the staged one, the members' steps differ and the resume says so.
#[test]
fn a_seeds_resume_finishes_the_member_commits_a_crash_cut_off() {
    use subgoal::train::members::{member_dir, train_seeds};
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("seeds-commit");
    let cfg = experiment(&dir, "bc", COLLECT, "", 10);
    let out = dir.join("seeds");
    let seeds_opts = |steps: u64, resume: bool| TrainOptions {
        config: if resume { None } else { Some(cfg.clone()) },
        resume,
        steps: Some(steps),
        ..opts(&cfg, &out)
    };
    train_seeds(&seeds_opts(10, false), &[3, 4]).unwrap();
    let at_10 = dir.join("member-4-at-10");
    copy_dir(&member_dir(&out, 4).join("checkpoint"), &at_10);
    train_seeds(&seeds_opts(20, true), &[3, 4]).unwrap();
    // Member 4's commit of step 20 never happened: its step-20 checkpoint is only staged.
    let m4 = member_dir(&out, 4);
    std::fs::rename(m4.join("checkpoint"), m4.join(".checkpoint.new")).unwrap();
    copy_dir(&at_10, &m4.join("checkpoint"));
    let resumed = train_seeds(&seeds_opts(30, true), &[3, 4]).unwrap();
    for s in &resumed {
        assert_eq!((s.start_step, s.step), (20, 30));
    }
    // Control: member 4 at step 10 with nothing staged cannot resume with member 3.
    std::fs::remove_dir_all(m4.join("checkpoint")).unwrap();
    copy_dir(&at_10, &m4.join("checkpoint"));
    let e = train_seeds(&seeds_opts(40, true), &[3, 4]).unwrap_err();
    assert!(e.to_string().contains("step 10"), "{e}");
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, to.join(path.file_name().unwrap())).unwrap();
    }
}

/// Every file under `dir` with its bytes (a damaged checkpoint's refusal changes none).
fn all_files(dir: &Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    let mut files = std::collections::BTreeMap::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            files.extend(all_files(&path));
        } else {
            files.insert(path.clone(), std::fs::read(&path).unwrap());
        }
    }
    files
}

#[test]
fn a_checkpoint_file_of_binary_garbage_or_deleted_is_a_damaged_checkpoint() {
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("damaged-json");
    let cfg = experiment(&dir, "bc", COLLECT, "", 10);
    let run = dir.join("run");
    train(&opts(&cfg, &run)).unwrap();
    let resume = TrainOptions {
        config: None,
        resume: true,
        steps: Some(20),
        ..opts(&cfg, &run)
    };
    for file in ["agent.json", "train_state.json"] {
        let path = run.join("checkpoint").join(file);
        let bytes = std::fs::read(&path).unwrap();
        let damages: [(&str, Option<&[u8]>); 2] = [
            ("not text", Some(&[0xff, 0xfe, 0x00, 0x81, 0xc3, 0x28])),
            ("missing", None),
        ];
        for (what, damage) in damages {
            match damage {
                Some(garbage) => std::fs::write(&path, garbage).unwrap(),
                None => std::fs::remove_file(&path).unwrap(),
            }
            let before = all_files(&run);
            let resumed = train(&resume).unwrap_err();
            let evaluated = subgoal::train::runner::eval_run(&run, Some(1), None).unwrap_err();
            for e in [resumed.to_string(), evaluated.to_string()] {
                assert!(
                    e.contains(&path.display().to_string())
                        && e.contains(what)
                        && e.contains("restore it from a copy"),
                    "{file} {what}: {e}"
                );
                assert!(
                    !e.contains("I/O error") && !e.contains("check the path"),
                    "{file} {what}: {e}"
                );
            }
            assert!(
                matches!(resumed, Error::Checkpoint { .. }),
                "{file} {what}: {resumed:?}"
            );
            assert_eq!(all_files(&run), before, "{file} {what}: run changed");
            std::fs::write(&path, &bytes).unwrap();
        }
    }
    assert_eq!(train(&resume).unwrap().step, 20, "restored: resumes");
}

#[test]
fn a_checkpoint_folder_without_train_state_is_refused_not_retrained() {
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("no-train-state");
    let cfg = experiment(&dir, "bc", COLLECT, "", 10);
    let run = dir.join("run");
    train(&opts(&cfg, &run)).unwrap();
    // `checkpoint/`, and the moved-aside `.checkpoint.old/` a crash between the renames
    // leaves, which the layout falls back to.
    for folder in ["checkpoint", ".checkpoint.old"] {
        if folder != "checkpoint" {
            std::fs::rename(run.join("checkpoint"), run.join(folder)).unwrap();
        }
        let ckpt = run.join(folder);
        let state = ckpt.join("train_state.json");
        let _ = std::fs::remove_file(&state);
        let before = all_files(&run);
        let resumed = train(&TrainOptions {
            config: None,
            resume: true,
            steps: Some(20),
            ..opts(&cfg, &run)
        })
        .unwrap_err()
        .to_string();
        let evaluated = subgoal::train::runner::eval_run(&run, Some(1), None)
            .unwrap_err()
            .to_string();
        for e in [&resumed, &evaluated] {
            assert!(
                e.contains(&state.display().to_string())
                    && e.contains("missing")
                    && e.contains("restore it from a copy")
                    && e.contains(&format!("remove {}", ckpt.display()))
                    && e.contains("new --out"),
                "{folder}: {e}"
            );
            assert!(!e.contains("no checkpoint"), "{folder}: {e}");
        }
        // Following the old advice (train without --resume) must not discard the checkpoint.
        let fresh = train(&opts(&cfg, &run)).unwrap_err().to_string();
        assert!(
            fresh.contains("damaged checkpoint")
                && fresh.contains(&state.display().to_string())
                && fresh.contains(&format!("remove {}", ckpt.display())),
            "{folder}: {fresh}"
        );
        assert_eq!(all_files(&run), before, "{folder}: run changed");
    }
}

/// Reads a TensorBoard event file by the format's own rules, checking both masked CRC-32Cs of
/// every record: the (step, tag, value) scalars and the steps of START session logs.
fn read_events(path: &Path) -> (Vec<(u64, String, f32)>, Vec<u64>, String) {
    use subgoal::report::tensorboard::masked_crc32c;
    let bytes = std::fs::read(path).unwrap();
    let (mut scalars, mut starts, mut version) = (Vec::new(), Vec::new(), String::new());
    let varint = |b: &[u8], i: &mut usize| -> u64 {
        let (mut v, mut shift) = (0u64, 0);
        loop {
            let byte = b[*i];
            *i += 1;
            v |= ((byte & 0x7f) as u64) << shift;
            if byte < 0x80 {
                return v;
            }
            shift += 7;
        }
    };
    // (field, wire type, payload range) of each field of a message.
    let fields = |b: &[u8]| -> Vec<(u64, u64, std::ops::Range<usize>)> {
        let (mut i, mut out) = (0, Vec::new());
        while i < b.len() {
            let key = varint(b, &mut i);
            let (field, wire) = (key >> 3, key & 7);
            let range = match wire {
                0 => {
                    let s = i;
                    varint(b, &mut i);
                    s..i
                }
                1 => (i..i + 8, i += 8).0,
                2 => {
                    let n = varint(b, &mut i) as usize;
                    (i..i + n, i += n).0
                }
                5 => (i..i + 4, i += 4).0,
                w => panic!("wire type {w}"),
            };
            out.push((field, wire, range));
        }
        out
    };
    let mut at = 0;
    while at < bytes.len() {
        let len_bytes = &bytes[at..at + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
        let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
        assert_eq!(crc, masked_crc32c(len_bytes), "length CRC at byte {at}");
        let data = &bytes[at + 12..at + 12 + len];
        let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
        assert_eq!(crc, masked_crc32c(data), "data CRC at byte {at}");
        at += 16 + len;
        let mut step = 0;
        for (field, _, r) in fields(data) {
            match field {
                2 => step = varint(&data[r], &mut 0),
                3 => version = String::from_utf8(data[r].to_vec()).unwrap(),
                5 => {
                    let summary = &data[r];
                    for (_, _, v) in fields(summary) {
                        let v = &summary[v];
                        let (mut tag, mut x) = (String::new(), f32::NAN);
                        for (f, _, q) in fields(v) {
                            match f {
                                1 => tag = String::from_utf8(v[q].to_vec()).unwrap(),
                                2 => x = f32::from_le_bytes(v[q].try_into().unwrap()),
                                _ => {}
                            }
                        }
                        scalars.push((step, tag, x));
                    }
                }
                6 => starts.push(step),
                _ => {}
            }
        }
    }
    (scalars, starts, version)
}

/// Every run folder says what made it (`run.json`: version, commit, command, host, device,
/// start/end per session), stamps each metrics line with the run's wall-clock so far, and
/// writes the same scalars as TensorBoard events whose records pass the format's CRC
/// checks; a resume adds a session, continues the clock and marks its step for TensorBoard.
#[test]
fn runs_record_their_sessions_and_write_tensorboard_events() {
    use subgoal::train::run_record::RunRecord;
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("run-record");
    let cfg = experiment(&dir, "bc", COLLECT, "", 20);
    let run = dir.join("run");
    train(&TrainOptions {
        stop_after: Some(10),
        ..opts(&cfg, &run)
    })
    .unwrap();
    let first: Vec<f64> = lines(&run)
        .iter()
        .map(|l| l["elapsed_s"].as_f64().unwrap())
        .collect();
    train(&TrainOptions {
        config: None,
        resume: true,
        ..opts(&cfg, &run)
    })
    .unwrap();
    let record: RunRecord =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(record.sessions.len(), 2);
    let (a, b) = (&record.sessions[0], &record.sessions[1]);
    assert_eq!(
        (a.start_step, a.end_step, b.start_step, b.end_step),
        (0, Some(10), 10, Some(20))
    );
    for s in [a, b] {
        assert_eq!(s.git_commit, subgoal::train::run_record::GIT_COMMIT);
        assert_eq!(s.device, "cpu");
        assert!(!s.host.is_empty() && !s.command.is_empty());
        assert!(s.started.ends_with('Z') && s.ended.as_deref() >= Some(s.started.as_str()));
        assert!(s.elapsed_s.unwrap() > 0.0);
    }
    let all = lines(&run);
    let elapsed: Vec<f64> = all
        .iter()
        .map(|l| l["elapsed_s"].as_f64().unwrap())
        .collect();
    assert_eq!(&elapsed[..first.len()], &first[..], "kept lines unchanged");
    assert!(
        elapsed.windows(2).all(|w| w[0] <= w[1]),
        "the clock runs on: {elapsed:?}"
    );

    let mut files: Vec<PathBuf> = std::fs::read_dir(run.join("tb"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert_eq!(files.len(), 2, "one event file per session");
    let mut points = Vec::new();
    let mut starts = Vec::new();
    for f in &files {
        let (scalars, s, version) = read_events(f);
        assert_eq!(version, "brain.Event:2");
        points.extend(scalars);
        starts.extend(s);
    }
    assert_eq!(starts, [10], "the resume's START marks its step");
    // Every numeric metric of every line is an event point, as kind/name.
    for l in &all {
        let (step, kind) = (l["step"].as_u64().unwrap(), l["kind"].as_str().unwrap());
        for (k, v) in l.as_object().unwrap() {
            let Some(x) = v.as_f64().filter(|_| k != "step" && k != "elapsed_s") else {
                continue;
            };
            let tag = format!("{kind}/{k}");
            assert!(
                points
                    .iter()
                    .any(|(s, t, y)| *s == step && *t == tag && *y == x as f32),
                "{tag} at {step} = {x} missing from the events"
            );
        }
    }
    assert!(points.iter().all(|(_, t, _)| !t.ends_with("elapsed_s")));
}

/// Deterministic actions of the agent in `run`'s checkpoint on a few fixed maze2d states.
fn checkpoint_actions(run: &Path) -> Vec<f32> {
    let agent = subgoal::agents::registry::load_checkpoint(
        &run.join("checkpoint"),
        &burn::tensor::Device::flex(),
    )
    .unwrap();
    let obs: Vec<f32> = (0..12)
        .map(|i| (i as f32 * 0.37).sin() * 2.0 + 2.0)
        .collect();
    agent.act(&obs, None, true).unwrap()
}

#[test]
fn init_from_starts_an_offline_run_from_an_earlier_runs_networks_at_its_own_settings() {
    let _hdf5 = children::writing_hdf5();
    let dir = scratch("offline-init-from");
    let cfg = experiment(&dir, "bcq", COLLECT, "", 20);
    let first = dir.join("first");
    train(&opts(&cfg, &first)).unwrap();

    // Seed 003's recipe in miniature: the same agent at lower rates (so low here that ten
    // steps cannot move it), from the first run's networks; and the same without them.
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "[agent.config.actor]",
        "[agent.config]\nactor_lr = 1e-9\ncritic_lr = 1e-9\nvae_lr = 1e-9\n[agent.config.actor]",
    );
    let write = |name: &str, init: &str| {
        let path = dir.join(name);
        std::fs::write(
            &path,
            text.replace("[train]\n", &format!("[train]\n{init}")),
        )
        .unwrap();
        path
    };
    let init = format!("init_from = {:?}\n", first.display().to_string());
    let (tuned_cfg, fresh_cfg) = (write("tuned.toml", &init), write("fresh.toml", ""));
    let (tuned, fresh) = (dir.join("tuned"), dir.join("fresh"));
    let s = train(&opts(&tuned_cfg, &tuned)).unwrap();
    assert_eq!((s.start_step, s.step), (0, 20), "a new run, counted from 0");
    train(&opts(&fresh_cfg, &fresh)).unwrap();

    let gap = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    };
    let want = checkpoint_actions(&first);
    assert!(
        gap(&checkpoint_actions(&tuned), &want) < 1e-4,
        "acts as the run it started from"
    );
    assert!(
        gap(&checkpoint_actions(&fresh), &want) > 1e-3,
        "fresh networks act otherwise"
    );
    let resolved = std::fs::read_to_string(tuned.join("config.toml")).unwrap();
    let resolved: toml::Value = toml::from_str(&resolved).unwrap();
    assert_eq!(
        resolved["agent"]["config"]["critic_lr"].as_float(),
        Some(1e-9)
    );
    assert!(resolved["train"]["init_from"].as_str().is_some());

    // A folder that is not a run is refused before anything is written, naming the key.
    let bad = write("bad.toml", "init_from = \"/nonexistent/run\"\n");
    match train(&opts(&bad, &dir.join("bad"))).unwrap_err() {
        Error::Config { message, .. } => assert!(message.contains("train.init_from"), "{message}"),
        e => panic!("{e:?}"),
    }
    assert!(!dir.join("bad").exists());
    // Another agent kind's run does not load into this one.
    let td3_bc = experiment(&dir, "td3_bc", COLLECT, "", 10);
    let other = dir.join("other");
    train(&opts(&td3_bc, &other)).unwrap();
    let wrong = write(
        "wrong.toml",
        &format!("init_from = {:?}\n", other.display().to_string()),
    );
    assert!(train(&opts(&wrong, &dir.join("wrong"))).is_err());
}

#[test]
fn folder_checks_tell_a_run_from_a_sweep_a_demo_and_a_seeds_folder() {
    use subgoal::train::run_folder::{check_resume, check_run_folder};
    let dir = scratch("folder-checks");
    let fix_of = |r: subgoal::Result<()>| match r {
        Err(Error::Run { fix, .. }) => fix,
        other => panic!("{other:?}"),
    };
    // A checkpoint folder is what makes a run (checkpoint_dir finds `checkpoint/`).
    let make_run = |run: &Path| std::fs::create_dir_all(run.join("checkpoint")).unwrap();

    let missing = dir.join("missing");
    assert!(matches!(check_run_folder(&missing), Err(Error::Run { path, .. }) if path == missing));
    assert!(matches!(
        check_resume(&missing, false),
        Err(Error::Run { .. })
    ));

    let run = dir.join("run");
    make_run(&run);
    check_run_folder(&run).unwrap();
    check_resume(&run, false).unwrap();

    // A sweep folder: the fix names one of its trials' runs.
    let sweep = dir.join("sweep");
    std::fs::create_dir_all(sweep.join("trials/abc/run")).unwrap();
    std::fs::write(sweep.join("spec.toml"), "").unwrap();
    let fix = fix_of(check_run_folder(&sweep));
    assert!(
        fix.contains(&sweep.join("trials/abc/run").display().to_string()),
        "{fix}"
    );

    // A demo folder (or a trial): its run/ holds the checkpoint.
    let demo = dir.join("demo");
    make_run(&demo.join("run"));
    let fix = fix_of(check_run_folder(&demo));
    assert!(
        fix.contains(&demo.join("run").display().to_string()),
        "{fix}"
    );

    // A --seeds folder resumed without --seeds: the fix gives the seeds as a range.
    let seeds = dir.join("seeds");
    for s in [3, 4, 5] {
        make_run(&seeds.join(format!("seed-{s}")));
    }
    let fix = fix_of(check_resume(&seeds, false));
    assert!(fix.contains("--seeds 3..6 --resume"), "{fix}");
    check_resume(&seeds, true).unwrap();
}
