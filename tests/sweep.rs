//! Sweeps: expansion and stable ids, an end-to-end local sweep of 8 CI-sized trials with its
//! report, a trial killed mid-run that the rerun completes alone, and a Ctrl-C'd sweep whose
//! rerun resumes the stopped trial exactly.

#[path = "common/children.rs"]
mod children;
#[path = "common/scratch.rs"]
mod scratch;

use scratch::Scratch;
use std::path::Path;
use subgoal::sweep::report;
use subgoal::sweep::spec::LoadedSpec;
use subgoal::sweep::{Sweep, TrialState};

/// A tiny IQL experiment on collected maze2d-umaze data.
const BASE: &str = r#"[env]
name = "maze2d-umaze"
[dataset]
collect = { steps = 1500, seed = 1 }
[agent]
kind = "iql"
[agent.config]
actor = { hidden = [8] }
critic = { hidden = [8] }
value = { hidden = [8] }
[train]
steps = 10
batch_size = 16
log_every = 5
eval_every = 0
eval_episodes = 1
checkpoint_every = 10
"#;

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn spec_text(base: &Path, extra: &str) -> String {
    format!(
        "base = {:?}\nmetric = \"score\"\nseeds = [0, 1]\n{extra}",
        base.display().to_string()
    )
}

#[test]
fn expansion_is_deterministic_and_ids_depend_only_on_settings() {
    let dir = Scratch::new("sweep", "expand");
    let base = write(&dir, "base.toml", BASE);
    let a = write(
        &dir,
        "a.toml",
        &spec_text(
            &base,
            "[axes]\n\"train.batch_size\" = [16, 32]\n\"agent.config.expectile\" = { linspace = [0.7, 0.9, 3] }\n",
        ),
    );
    // The same axes written in the other order.
    let b = write(
        &dir,
        "b.toml",
        &spec_text(
            &base,
            "[axes]\n\"agent.config.expectile\" = { linspace = [0.7, 0.9, 3] }\n\"train.batch_size\" = [16, 32]\n",
        ),
    );
    let ta = LoadedSpec::load(&a).unwrap().trials().unwrap();
    let tb = LoadedSpec::load(&b).unwrap().trials().unwrap();
    assert_eq!(ta.len(), 2 * 3 * 2);
    let ids =
        |t: &[subgoal::sweep::spec::Trial]| t.iter().map(|t| t.id.clone()).collect::<Vec<_>>();
    assert_eq!(
        ids(&ta),
        ids(&tb),
        "axis order in the file does not change ids"
    );
    let unique: std::collections::BTreeSet<_> = ids(&ta).into_iter().collect();
    assert_eq!(unique.len(), 12, "every trial has its own id");
    // Seeds are innermost and land in train.seed; linspace hits both ends.
    assert_eq!(ta[0].seed, 0);
    assert_eq!(ta[1].seed, 1);
    assert_eq!(ta[1].config["train"]["seed"].as_integer(), Some(1));
    let expectiles: std::collections::BTreeSet<String> = ta
        .iter()
        .map(|t| t.settings["agent.config.expectile"].to_string())
        .collect();
    assert_eq!(
        expectiles.into_iter().collect::<Vec<_>>(),
        ["0.7", "0.8", "0.9"]
    );
    assert_eq!(
        ta[0].setting_id(),
        ta[1].setting_id(),
        "seeds of one setting"
    );

    // Random search: the same seed draws the same settings; another seed others.
    let random = |seed: u64| {
        let p = write(
            &dir,
            &format!("r{seed}.toml"),
            &spec_text(
                &base,
                &format!(
                    "[random]\nbudget = 4\nseed = {seed}\n[random.axes]\n\"agent.config.beta\" = {{ log_uniform = [0.5, 10.0] }}\n\"train.batch_size\" = {{ choice = [8, 16] }}\n"
                ),
            ),
        );
        LoadedSpec::load(&p).unwrap().trials().unwrap()
    };
    let (r1, r2, r3) = (random(3), random(3), random(4));
    assert_eq!(r1.len(), 8);
    assert_eq!(ids(&r1), ids(&r2));
    assert_ne!(ids(&r1), ids(&r3));
    for t in &r1 {
        let beta = t.settings["agent.config.beta"].as_float().unwrap();
        assert!((0.5..=10.0).contains(&beta), "{beta}");
    }

    // Bad keys and values are found before anything runs, naming the trial and key.
    let bad = write(
        &dir,
        "bad.toml",
        &spec_text(&base, "[axes]\n\"agent.config.expectyle\" = [0.8]\n"),
    );
    let err = LoadedSpec::load(&bad)
        .unwrap()
        .trials()
        .unwrap_err()
        .to_string();
    assert!(err.contains("expectyle"), "{err}");
    let bad = write(
        &dir,
        "bad2.toml",
        &spec_text(&base, "[axes]\n\"train.batch_size\" = [0]\n"),
    );
    let err = LoadedSpec::load(&bad)
        .unwrap()
        .trials()
        .unwrap_err()
        .to_string();
    assert!(err.contains("batch_size"), "{err}");
    let bad = write(&dir, "bad3.toml", &spec_text(&base, "bogus = 1\n"));
    let err = LoadedSpec::load(&bad).unwrap_err().to_string();
    assert!(err.contains("bogus"), "{err}");
    // A plan sweep varies planner settings only.
    let plan = write(
        &dir,
        "plan.toml",
        "kind = \"plan\"\nrun = \"runs/x\"\nmetric = \"higoc.success_rate\"\n[axes]\n\"train.steps\" = [1]\n",
    );
    let err = LoadedSpec::load(&plan).unwrap_err().to_string();
    assert!(err.contains("planner"), "{err}");
    // …and trains nothing to batch.
    for key in ["batch_seeds", "batch_settings"] {
        let plan = write(
            &dir,
            "plan.toml",
            &format!(
                "kind = \"plan\"\nrun = \"runs/x\"\nmetric = \"higoc.success_rate\"\n{key} = true\n"
            ),
        );
        let err = LoadedSpec::load(&plan).unwrap_err().to_string();
        assert!(
            err.contains(&format!("plan.toml:4: `{key}` batches training")),
            "{err}"
        );
    }
    // A plan sweep chooses its planner's device; a train sweep has none to choose.
    let spec: subgoal::sweep::spec::SweepSpec = toml::from_str(
        "kind = \"plan\"\nrun = \"runs/x\"\nmetric = \"higoc.success_rate\"\nplanner_device = \"wgpu\"\n",
    )
    .unwrap();
    assert_eq!(spec.planner_device, subgoal::nn::device::DeviceChoice::Wgpu);
    let train = write(
        &dir,
        "train-device.toml",
        &spec_text(&base, "planner_device = \"wgpu\"\n"),
    );
    match LoadedSpec::load(&train).unwrap_err() {
        subgoal::Error::Config { line, .. } => assert!(line.is_some()),
        e => panic!("{e:?}"),
    }
}

/// The error of `Sweep::create` for a spec with `extra` (after `base`, `seeds`) and the
/// sweep folder it was given, which must not have been made: nothing ran.
fn create_error(dir: &Path, name: &str, extra: &str) -> (std::path::PathBuf, String) {
    let base = write(dir, "base.toml", BASE);
    let spec = write(
        dir,
        name,
        &format!(
            "base = {:?}\nseeds = [0, 1]\n{extra}",
            base.display().to_string()
        ),
    );
    let out = dir.join(format!("{name}.out"));
    let err = match Sweep::create(&spec, &out) {
        Ok(s) => panic!("{name}: {} trials accepted", s.trials.len()),
        Err(e) => e.to_string(),
    };
    assert!(!out.exists(), "{name}: the sweep folder was made: {err}");
    assert!(
        err.starts_with(&format!("{}:", spec.display())),
        "{name}: names the spec file: {err}"
    );
    assert!(
        !err.contains(&base.display().to_string()),
        "{name}: does not blame the base config: {err}"
    );
    assert_eq!(err.matches("fix:").count(), 1, "{name}: one fix: {err}");
    (spec, err)
}

#[test]
fn an_unknown_metric_is_an_error_naming_the_metrics_the_trials_record() {
    let dir = Scratch::new("sweep", "metric");
    let axes = "[axes]\n\"agent.config.expectile\" = [0.7, 0.9]\n";
    let (_, err) = create_error(&dir, "scorez.toml", &format!("metric = \"scorez\"\n{axes}"));
    assert!(
        err.contains(".toml:3: `metric`") && err.contains("\"scorez\""),
        "{err}"
    );
    // maze2d-umaze's plain evaluation: return, D4RL score and success.
    assert!(err.contains("return, score, success_rate"), "{err}");
    // A planner metric needs a HiGOC ([cvae]) config.
    let (_, err) = create_error(
        &dir,
        "planner.toml",
        &format!("metric = \"higoc.success_rate\"\n{axes}"),
    );
    assert!(err.contains("return, score, success_rate"), "{err}");
    let base = write(&dir, "base.toml", BASE);
    let ok = write(
        &dir,
        "ok.toml",
        &format!(
            "base = {:?}\nmetric = \"success_rate\"\n{axes}",
            base.display().to_string()
        ),
    );
    let spec = LoadedSpec::load(&ok).unwrap();
    assert_eq!(spec.check_metric(&spec.trials().unwrap()).unwrap(), 0);
}

#[test]
fn missing_datasets_are_an_error_before_any_trial_runs() {
    let dir = Scratch::new("sweep", "nodata");
    let data = dir.join("medium.hdf5");
    let base = write(
        &dir,
        "base.toml",
        &BASE.replace(
            "collect = { steps = 1500, seed = 1 }",
            &format!("path = {:?}", data.display().to_string()),
        ),
    );
    let spec = write(
        &dir,
        "spec.toml",
        &format!(
            "base = {:?}\nseeds = [0]\nmetric = \"score\"\n[axes]\n\"train.batch_size\" = [16, 32]\n",
            base.display().to_string()
        ),
    );
    let out = dir.join("out");
    let Err(err) = Sweep::create(&spec, &out).map(drop) else {
        panic!("a sweep over missing data was accepted");
    };
    let err = err.to_string();
    assert!(
        err.contains("do not exist") && err.contains(&data.display().to_string()),
        "{err}"
    );
    assert!(err.contains("subgoal collect"), "{err}");
    assert!(!out.exists(), "nothing was made");
    // antmaze data: the fix names the collector with the released goal-reaching ant.
    let spec = write(
        &dir,
        "antmaze.toml",
        &format!(
            "base = {:?}\nseeds = [0]\nmetric = \"score\"\n[axes]\n\"env.name\" = [\"antmaze-umaze\"]\n",
            base.display().to_string()
        ),
    );
    let err = Sweep::create(&spec, &out)
        .map(drop)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("models/ant-reacher") && err.contains("--variant diverse"),
        "{err}"
    );
}

#[test]
fn out_of_range_agent_values_are_errors_before_any_trial_runs() {
    let dir = Scratch::new("sweep", "ranges");
    // The 0.7 trial is valid; the 1.5 one fails IQL's own check, which `subgoal train` runs
    // only when it builds the agent.
    let (_, err) = create_error(
        &dir,
        "expectile.toml",
        "metric = \"score\"\n[axes]\n\"agent.config.expectile\" = [0.7, 1.5]\n",
    );
    assert!(
        err.contains(".toml:5: axis `agent.config.expectile` = 1.5"),
        "names the line, key and value: {err}"
    );
    assert!(
        err.contains("strictly between 0 and 1"),
        "the reason: {err}"
    );
    // Another axis beside it is not blamed.
    let (_, err) = create_error(
        &dir,
        "two-axes.toml",
        "metric = \"score\"\n[axes]\n\"agent.config.discount\" = [0.99, 2.0]\n\
         \"train.batch_size\" = [8, 16]\n",
    );
    assert!(
        err.contains("axis `agent.config.discount` = 2.0") && err.contains("discount"),
        "{err}"
    );
    // A random draw out of range names the random axis and the value drawn.
    let (_, err) = create_error(
        &dir,
        "random.toml",
        "metric = \"score\"\n[random]\nbudget = 2\n[random.axes]\n\
         \"agent.config.tau\" = { uniform = [1.5, 2.0] }\n",
    );
    assert!(
        err.contains(".toml:7: axis `agent.config.tau` = 1.") && err.contains("(0, 1]"),
        "{err}"
    );
    // A bad value in the base config is the base's fault, named as such.
    let bad_base = write(
        &dir,
        "bad_base.toml",
        &BASE.replace("[agent.config]\n", "[agent.config]\nexpectile = 1.5\n"),
    );
    let spec = write(
        &dir,
        "bad_base_spec.toml",
        &format!(
            "base = {:?}\nmetric = \"score\"\n[axes]\n\"train.batch_size\" = [8, 16]\n",
            bad_base.display().to_string()
        ),
    );
    let err = LoadedSpec::load(&spec)
        .unwrap()
        .trials()
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&format!("the base config {}", bad_base.display()))
            && err.contains("expectile")
            && !err.contains("axis `train.batch_size`"),
        "{err}"
    );
}

#[test]
fn axis_errors_name_the_spec_file_the_key_the_forms_and_one_fix() {
    let dir = Scratch::new("sweep", "axis-errors");
    // A misspelt key: the spec's line of that axis, not the base config's.
    let (_, err) = create_error(
        &dir,
        "key.toml",
        "metric = \"score\"\n[axes]\n\"agent.config.expectilee\" = [0.7, 0.9]\n",
    );
    assert!(
        err.contains(".toml:5: axis `agent.config.expectilee` = 0.7: unknown field `expectilee`"),
        "{err}"
    );
    let (_, err) = create_error(
        &dir,
        "section.toml",
        "metric = \"score\"\n[axes]\n\"nosuch.key\" = [1]\n",
    );
    assert!(
        err.contains("axis `nosuch.key` = 1: unknown field `nosuch`"),
        "{err}"
    );
    // A scalar axis, and a stray spec key under [axes]: the forms an axis takes.
    for (name, line, key, value) in [
        (
            "scalar.toml",
            "\"agent.config.expectile\" = 0.7",
            "agent.config.expectile",
            "0.7",
        ),
        ("stray.toml", "max_attempts = 3", "max_attempts", "3"),
    ] {
        let (_, err) = create_error(
            &dir,
            name,
            &format!("metric = \"score\"\n[axes]\n\"train.batch_size\" = [8]\n{line}\n"),
        );
        assert!(
            err.contains(&format!(
                ".toml:6: axis `{key}` = {value}: expected a list of values"
            )),
            "{err}"
        );
        assert!(err.contains("linspace = [lo, hi, n]"), "{err}");
        assert!(err.contains(&format!("\"{key}\" = [{value}]")), "{err}");
        assert!(!err.contains("untagged"), "{err}");
    }
    let (_, err) = create_error(
        &dir,
        "linspace.toml",
        "metric = \"score\"\n[axes]\n\"agent.config.expectile\" = { linspace = [0.7, 0.9] }\n",
    );
    assert!(
        err.contains(".toml:5: axis `agent.config.expectile`") && err.contains("linspace"),
        "{err}"
    );
    let (_, err) = create_error(
        &dir,
        "random.toml",
        "metric = \"score\"\n[random]\nbudget = 2\n[random.axes]\n\"agent.config.tau\" = 0.5\n",
    );
    assert!(
        err.contains(".toml:7: random axis `agent.config.tau` = 0.5")
            && err.contains("uniform")
            && err.contains("choice"),
        "{err}"
    );
    // `max_members`: only where trials batch, and within what one model trains.
    for (name, extra, want) in [
        (
            "cap-alone.toml",
            "max_members = 4\n",
            "this spec batches nothing",
        ),
        (
            "cap-zero.toml",
            "batch_seeds = true\nmax_members = 0\n",
            "1 to 1024 members",
        ),
        (
            "cap-big.toml",
            "batch_settings = true\nmax_members = 5000\n",
            "`max_members` = 5000",
        ),
    ] {
        let (_, err) = create_error(&dir, name, &format!("metric = \"score\"\n{extra}"));
        let line = 3 + extra.lines().count();
        assert!(
            err.contains(&format!(".toml:{line}: ")) && err.contains(want),
            "{name}: {err}"
        );
    }
}

#[test]
fn a_local_sweep_of_8_trials_runs_reports_and_reruns_nothing() {
    let _hdf5 = children::writing_hdf5();
    let dir = Scratch::new("sweep", "local");
    let base = write(&dir, "base.toml", BASE);
    let spec = write(
        &dir,
        "spec.toml",
        &spec_text(
            &base,
            "[axes]\n\"train.batch_size\" = [8, 16]\n\"agent.config.expectile\" = [0.7, 0.9]\n",
        ),
    );
    let out = dir.join("sweep");
    let sweep = Sweep::create(&spec, &out).unwrap();
    assert_eq!(sweep.trials.len(), 8);
    let p = sweep.run_local(2, true).unwrap();
    assert_eq!((p.done, p.failed, p.pending), (8, 0, 0));
    let r = report::build(&sweep);
    assert_eq!(r.rows.len(), 4);
    assert!(r.missing.is_empty());
    assert_eq!(r.rows.iter().filter(|row| row.best).count(), 1);
    for row in &r.rows {
        assert_eq!((row.seeds_done, row.seeds_total), (2, 2));
        // The row's mean ± std is that of its two seeds' scores (population std: |a − b| / 2).
        let scores: Vec<f64> = sweep
            .trials
            .iter()
            .filter(|t| t.setting_id() == row.setting_id)
            .map(|t| match sweep.state(t) {
                TrialState::Done(r) => r.metrics["score"],
                other => panic!("trial {} not done: {other:?}", t.id),
            })
            .collect();
        let [a, b] = scores[..] else {
            panic!("{scores:?}")
        };
        let (m, s) = row.metrics["score"];
        assert!(m.is_finite(), "{m}");
        assert!((m - (a + b) / 2.0).abs() <= 1e-12, "mean {m} of {a}, {b}");
        assert!(
            (s - (a - b).abs() / 2.0).abs() <= 1e-12,
            "std {s} of {a}, {b}"
        );
    }
    // Every trial recorded exactly the metrics `metric_names` predicts from its config.
    let names = sweep.spec.metric_names(&sweep.trials).unwrap();
    for (t, names) in sweep.trials.iter().zip(&names) {
        let TrialState::Done(result) = sweep.state(t) else {
            panic!("trial {} not done", t.id)
        };
        assert_eq!(
            result.metrics.keys().collect::<Vec<_>>(),
            names.iter().collect::<Vec<_>>(),
            "trial {}",
            t.label()
        );
    }
    let best = r.rows.iter().find(|row| row.best).unwrap();
    assert!(
        r.rows
            .iter()
            .all(|row| row.metrics["score"].0 <= best.metrics["score"].0)
    );
    let files = r.write(&sweep).unwrap();
    for name in ["report.md", "report.csv", "report.json"] {
        assert!(out.join(name).exists(), "{name}");
    }
    let csv = std::fs::read_to_string(out.join("report.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5, "header + one line per setting");
    assert!(
        files
            .iter()
            .any(|f| f.ends_with("plots/train_batch_size.png")),
        "{files:?}"
    );

    // Rerunning finds every result and runs nothing; reopening the folder sees the same.
    let stamp = |s: &Sweep| {
        s.trials
            .iter()
            .map(|t| {
                std::fs::metadata(s.trial_dir(t).join("result.json"))
                    .unwrap()
                    .modified()
                    .unwrap()
            })
            .collect::<Vec<_>>()
    };
    let before = stamp(&sweep);
    let again = Sweep::create(&spec, &out).unwrap();
    assert!(again.pending().is_empty());
    again.run_local(2, true).unwrap();
    assert_eq!(stamp(&again), before);
    let reopened = Sweep::open(&out).unwrap();
    assert_eq!(reopened.progress().done, 8);
}

/// `batch_seeds = true`: each setting's seeds train as one batched model and every trial
/// gets the result (and the run folder) its separate run gives. `batch_settings = true`:
/// the two expectile settings' six trials train as one model, with the same results.
/// Sweeps of `base` with the seeds and axes `grid` (spec lines; metric `return`), one per way
/// of training their trials, in `dir/<way>/`: alone, `batch_seeds`, `batch_settings`, and
/// with the spec lines `other`.
fn sweeps_by_way(dir: &Path, base: &Path, grid: &str, other: &str) -> [Sweep; 4] {
    let ways = [
        ("alone", ""),
        ("grouped", "batch_seeds = true\n"),
        ("settings", "batch_settings = true\n"),
        ("other", other),
    ];
    ways.map(|(way, lines)| {
        let text = format!(
            "base = {:?}\nmetric = \"return\"\n{lines}{grid}",
            base.display().to_string()
        );
        let spec = write(dir, &format!("{way}.toml"), &text);
        Sweep::create(&spec, &dir.join(way)).unwrap()
    })
}

#[test]
fn batched_seed_groups_give_the_results_of_separate_trials() {
    let _hdf5 = children::writing_hdf5();
    let dir = Scratch::new("sweep", "batch-seeds");
    let base = write(
        &dir,
        "base.toml",
        &BASE.replace(
            "eval_every = 0\neval_episodes = 1",
            "eval_every = 0\neval_episodes = 2",
        ),
    );
    let [alone, grouped, settings, capped] = sweeps_by_way(
        &dir,
        &base,
        "seeds = [0, 1, 2]\n[axes]\n\"agent.config.expectile\" = [0.7, 0.9]\n",
        // At most 2 members per model: the six trials of the one group in three parts, the
        // middle one across both settings.
        "batch_settings = true\nmax_members = 2\n",
    );
    // What `sweep run` announces: the batched models it will train.
    assert!(alone.batched_groups().is_empty());
    assert_eq!(grouped.batched_groups(), [3, 3], "one model per setting");
    assert_eq!(
        settings.batched_groups(),
        [6],
        "one model for both settings"
    );
    assert_eq!(capped.batched_groups(), [2, 2, 2], "three parts of two");
    assert_eq!(alone.run_local(2, true).unwrap().done, 6);
    assert_eq!(grouped.run_local(2, true).unwrap().done, 6);
    assert_eq!(settings.run_local(2, true).unwrap().done, 6);
    assert_eq!(capped.run_local(2, true).unwrap().done, 6);
    assert!(settings.batched_groups().is_empty(), "nothing left to run");
    let all_seeds: Vec<u64> = settings.trials.iter().map(|t| t.seed).collect();
    assert_eq!(all_seeds, [0, 1, 2, 0, 1, 2]);
    for (batched, how) in [
        (&grouped, "batched"),
        (&settings, "batched with both settings"),
        (&capped, "batched two at a time"),
    ] {
        for (a, g) in alone.trials.iter().zip(&batched.trials) {
            assert_eq!(a.id, g.id, "the execution option does not change trial ids");
            let x = result_of(&alone, a).metrics["return"];
            let y = result_of(batched, g).metrics["return"];
            assert!(
                close(x, y),
                "trial {} ({}, seed {}): alone {x}, {how} {y}",
                a.id,
                a.label(),
                a.seed
            );
        }
    }
    let parts: Vec<Vec<u64>> = capped
        .trials
        .iter()
        .map(|t| result_of(&capped, t).batched_seeds)
        .collect();
    assert_eq!(
        parts,
        [[0, 1], [0, 1], [2, 0], [2, 0], [1, 2], [1, 2]],
        "each trial records the seeds of its part"
    );
    for g in &settings.trials {
        let rg = result_of(&settings, g);
        // One batched model for all six (the expectile is a per-member key of IQL).
        assert_eq!(rg.batched_seeds, all_seeds, "trial {}", g.label());
        let run = settings.trial_dir(g).join("run");
        let text = std::fs::read_to_string(run.join("config.toml")).unwrap();
        let expectile = &g.settings["agent.config.expectile"];
        assert!(
            text.contains(&format!("expectile = {expectile}"))
                && text.contains(&format!("seed = {}", g.seed)),
            "{text}"
        );
    }
    // Each member trained with its own expectile: its last value loss is its separate
    // run's, and differs from that of the same seed under the other setting.
    let value_losses = |s: &Sweep| -> Vec<f64> {
        s.trials
            .iter()
            .map(|t| last_train_metric(&s.trial_dir(t).join("run"), "value_loss"))
            .collect()
    };
    let (want, got) = (value_losses(&alone), value_losses(&settings));
    assert!(
        want.iter().zip(&got).all(|(&w, &g)| close(w, g)),
        "value losses: alone {want:?}, batched with both settings {got:?}"
    );
    assert!(
        (0..3).all(|k| (got[k] - got[k + 3]).abs() > 1e-6),
        "the two expectiles gave the same value losses {got:?}"
    );
    for g in &grouped.trials {
        let run = grouped.trial_dir(g).join("run");
        assert!(
            run.join("checkpoint/agent.json").exists(),
            "{}",
            run.display()
        );
        let text = std::fs::read_to_string(run.join("config.toml")).unwrap();
        assert!(text.contains(&format!("seed = {}", g.seed)), "{text}");
    }
    // One batched run per setting: every trial records the seeds it trained with, all of
    // its setting's; the separate trials record none.
    for (a, g) in alone.trials.iter().zip(&grouped.trials) {
        let seeds = |s: &Sweep, t| match s.state(t) {
            TrialState::Done(r) => r.batched_seeds,
            other => panic!("trial {} not done: {other:?}", t.id),
        };
        assert_eq!(seeds(&grouped, g), [0, 1, 2], "trial {}", g.label());
        assert!(seeds(&alone, a).is_empty(), "trial {}", a.label());
    }
    assert!(
        !dir.join("grouped/groups")
            .read_dir()
            .is_ok_and(|mut d| d.next().is_some())
    );
}

/// A batched trial's figure against its separate run's: equal up to float summation order.
fn close(alone: f64, batched: f64) -> bool {
    (alone - batched).abs() <= 1e-3 * (1.0 + alone.abs())
}

/// `name` in the last train line of `run`'s metrics.jsonl.
fn last_train_metric(run: &Path, name: &str) -> f64 {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let line = text
        .lines()
        .rev()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .find(|v| v["kind"] == "train")
        .unwrap_or_else(|| panic!("{}: no train line", run.display()));
    line[name]
        .as_f64()
        .unwrap_or_else(|| panic!("{}: no {name} in {line}", run.display()))
}

/// A done trial's result; panics naming the trial otherwise.
fn result_of(s: &Sweep, t: &subgoal::sweep::spec::Trial) -> subgoal::sweep::TrialResult {
    let TrialState::Done(r) = s.state(t) else {
        panic!("trial {} not done", t.id)
    };
    r
}

#[test]
fn a_trial_killed_mid_run_is_rerun_alone() {
    let _children = children::spawning();
    let dir = Scratch::new("sweep", "fault");
    // Slow enough that the kill lands inside a trial: 1000 steps each, one job.
    let base = write(
        &dir,
        "base.toml",
        &BASE.replace("steps = 10\n", "steps = 1000\n"),
    );
    let spec = write(
        &dir,
        "spec.toml",
        &spec_text(&base, "[axes]\n\"train.batch_size\" = [8, 16]\n"),
    );
    let out = dir.join("sweep");
    let bin = env!("CARGO_BIN_EXE_subgoal");
    let mut child = std::process::Command::new(bin)
        .args(["sweep", "run", "--jobs", "1", "--spec"])
        .arg(&spec)
        .arg("--out")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once the first trial has finished and the second has started.
    let limit = std::time::Duration::from_secs(300);
    let deadline = std::time::Instant::now() + limit;
    let sweep = loop {
        std::thread::sleep(std::time::Duration::from_millis(20));
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "after {limit:?} the sweep had not finished its first trial and started the second; \
                 progress: {:?}",
                Sweep::open(&out).map(|s| s.progress()).ok()
            );
        }
        if let Ok(s) = Sweep::open(&out) {
            let started = s
                .trials
                .iter()
                .filter(|t| s.trial_dir(t).join("attempts.json").exists())
                .count();
            if s.progress().done == 1 && started == 2 {
                break s;
            }
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the sweep ended before it was killed"
        );
    };
    child.kill().unwrap();
    child.wait().unwrap();
    let p = sweep.progress();
    assert!(p.done <= 2 && p.pending >= 1, "{p:?}");
    // (trial, attempts before the rerun): the killed one has 1 recorded, the unstarted ones
    // none; the kill is judged: not counted if its checkpoint advanced, counted otherwise.
    let killed: Vec<_> = sweep
        .trials
        .iter()
        .filter_map(|t| match sweep.state(t) {
            TrialState::Pending(a) => Some((t, a)),
            _ => None,
        })
        .collect();
    let recorded: Vec<_> = killed
        .iter()
        .filter_map(|(t, _)| std::fs::read_to_string(sweep.trial_dir(t).join("attempts.json")).ok())
        .map(|s| serde_json::from_str::<subgoal::sweep::Attempts>(&s).unwrap())
        .collect();
    assert_eq!(recorded.len(), 1, "one trial was killed");
    assert_eq!((recorded[0].attempts, &recorded[0].last_error), (1, &None));
    let judged = &killed
        .iter()
        .find(|(_, a)| a.last_error.is_some())
        .unwrap()
        .1;
    let reason = judged.last_error.as_deref().unwrap();
    assert!(reason.starts_with(subgoal::sweep::KILLED), "{reason}");
    assert_eq!(
        judged.attempts,
        usize::from(!reason.ends_with("not counted"))
    );
    let r = report::build(&sweep);
    assert!(
        r.missing
            .iter()
            .all(|m| m.reason.contains("killed (no error recorded)") || m.reason == "not run"),
        "{:?}",
        r.missing
    );
    let done: Vec<_> = sweep
        .trials
        .iter()
        .filter(|t| matches!(sweep.state(t), TrialState::Done(_)))
        .map(|t| {
            (
                t.id.clone(),
                std::fs::read(sweep.trial_dir(t).join("result.json")).unwrap(),
            )
        })
        .collect();
    // The rerun completes exactly the missing trials and leaves the finished one alone.
    let again = Sweep::create(&spec, &out).unwrap();
    assert_eq!(again.pending().len(), killed.len());
    let p = again.run_local(1, true).unwrap();
    assert_eq!((p.done, p.failed), (again.trials.len(), 0));
    for (id, bytes) in done {
        let t = again.trials.iter().find(|t| t.id == id).unwrap();
        assert_eq!(
            std::fs::read(again.trial_dir(t).join("result.json")).unwrap(),
            bytes
        );
    }
    for (t, before) in killed.iter().map(|(t, a)| (t, a.attempts)) {
        let TrialState::Done(_) = again.state(t) else {
            panic!("trial {} was not completed", t.id)
        };
        let a: subgoal::sweep::Attempts = serde_json::from_str(
            &std::fs::read_to_string(again.trial_dir(t).join("attempts.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(
            a.attempts,
            before + 1,
            "a killed attempt counts unless its checkpoint advanced"
        );
    }
}

/// Writes trial `t`'s attempts.json as a killed attempt leaves it (`last_error` null).
fn killed_attempt(s: &Sweep, t: &subgoal::sweep::spec::Trial, json: &str) {
    std::fs::write(s.trial_dir(t).join("attempts.json"), json).unwrap();
    let _ = std::fs::remove_file(s.trial_dir(t).join("result.json"));
}

#[test]
fn killed_attempts_count_only_when_their_checkpoint_did_not_advance() {
    let _children = children::spawning();
    let dir = Scratch::new("sweep", "killed");
    let base = write(&dir, "base.toml", BASE);
    let spec = write(
        &dir,
        "spec.toml",
        &format!(
            "base = {:?}\nmetric = \"score\"\nseeds = [0]\nmax_attempts = 2\n",
            base.display().to_string()
        ),
    );
    let out = dir.join("sweep");
    let sweep = Sweep::create(&spec, &out).unwrap();
    // A finished trial has its run's checkpoint at step 10 (`checkpoint_every = 10`).
    assert_eq!(sweep.run_local(1, true).unwrap().done, 1);
    let t = &sweep.trials[0];
    let attempts = |s: &Sweep| match s.state(t) {
        TrialState::Pending(a) => (false, a),
        TrialState::Failed(a) => (true, a),
        TrialState::Done(_) => panic!("the trial is done"),
    };

    // Two SIGKILLs, the last while its checkpoint advanced 5 -> 10: that one is not counted.
    killed_attempt(
        &sweep,
        t,
        r#"{"attempts":2,"last_error":null,"start_step":5}"#,
    );
    let (failed, a) = attempts(&sweep);
    assert!(!failed, "{a:?}");
    assert_eq!(a.attempts, 1);
    assert!(a.last_error.unwrap().ends_with("not counted"));
    assert!(sweep.pending() == [0]);
    // An attempt file from before start steps were recorded: it started with no checkpoint.
    killed_attempt(&sweep, t, r#"{"attempts":2,"last_error":null}"#);
    assert_eq!(attempts(&sweep).1.attempts, 1);

    // Killed with no progress (its checkpoint was at 10 when it started): it counts, with a
    // reason, and the hint says how to retry a trial failed for good.
    killed_attempt(
        &sweep,
        t,
        r#"{"attempts":2,"last_error":null,"start_step":10}"#,
    );
    let (failed, a) = attempts(&sweep);
    assert!(failed, "{a:?}");
    assert_eq!(
        (a.attempts, a.last_error.as_deref()),
        (2, Some(subgoal::sweep::KILLED))
    );
    let r = report::build(&sweep);
    assert_eq!(
        r.missing[0].reason,
        "failed after 2 attempts: killed (no error recorded)"
    );
    let p = sweep.progress();
    let hint = sweep.missing_hint(&p).unwrap();
    assert!(
        hint.contains("max_attempts") && hint.contains("attempts.json"),
        "{hint}"
    );
    assert!(!hint.contains("to run them"), "{hint}");

    // An attempt whose process still runs (another live pid) is not judged killed.
    let mut sleep = std::process::Command::new("sleep")
        .arg("600")
        .spawn()
        .unwrap();
    killed_attempt(
        &sweep,
        t,
        &format!(
            r#"{{"attempts":1,"last_error":null,"start_step":5,"pid":{}}}"#,
            sleep.id()
        ),
    );
    let (failed, a) = attempts(&sweep);
    let _ = sleep.kill();
    let _ = sleep.wait();
    assert!(!failed);
    assert_eq!((a.attempts, a.last_error), (1, None));

    // Raising max_attempts retries a trial failed for good; the attempt is counted and the
    // rerun records its start step and clears the old reason.
    killed_attempt(
        &sweep,
        t,
        r#"{"attempts":2,"last_error":null,"start_step":10}"#,
    );
    assert!(sweep.pending().is_empty());
    let raised = write(
        &dir,
        "spec.toml",
        &std::fs::read_to_string(&spec)
            .unwrap()
            .replace("max_attempts = 2", "max_attempts = 3"),
    );
    let again = Sweep::create(&raised, &out).unwrap();
    assert_eq!(again.pending(), [0]);
    let p = again.run_local(1, true).unwrap();
    assert_eq!((p.done, p.failed), (1, 0));
    assert_eq!(again.missing_hint(&p), None);
    let a: subgoal::sweep::Attempts = serde_json::from_str(
        &std::fs::read_to_string(again.trial_dir(t).join("attempts.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        (a.attempts, a.start_step, a.last_error),
        (3, Some(10), None)
    );
}

#[test]
fn every_sweep_spec_in_configs_parses_and_train_specs_expand() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = root.join("configs/sweeps");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let spec: subgoal::sweep::spec::SweepSpec =
            toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        if spec.kind == subgoal::sweep::spec::SweepKind::Train {
            // Paths in specs are relative to the repository root.
            let cwd = std::env::current_dir().unwrap();
            std::env::set_current_dir(root).unwrap();
            let trials = LoadedSpec::load(&path).and_then(|s| {
                let trials = s.trials()?;
                Ok((s.check_metric(&trials)?, trials))
            });
            std::env::set_current_dir(cwd).unwrap();
            let (unranked, trials) = trials.unwrap_or_else(|e| panic!("{e}"));
            assert!(!trials.is_empty());
            assert_eq!(
                unranked,
                0,
                "{}: every trial records the metric",
                path.display()
            );
        }
        n += 1;
    }
    assert!(n >= 2, "configs/sweeps holds the example specs");
}

/// `BASE` as a tiny HiGOC experiment: goal sampling, a small CVAE, a quick planner.
fn higoc_base() -> String {
    format!(
        "{BASE}[sampler]\nkind = \"goal\"\n[sampler.goal]\nreward = {{ kind = \"sparse\", epsilon = 0.5 }}\n\
         [cvae]\nhidden = [8]\nepochs = 2\nspacing = 20\nmax_steps_per_epoch = 3\nbatch_size = 128\n\
         [planner]\nepisodes = 2\npatience = 30\ncem = {{ samples = 16, horizon = 2, iterations = 2 }}\n"
    )
    .replace("steps = 1500", "steps = 4000")
}

#[test]
fn a_higoc_train_sweep_batches_its_seeds_and_plans_with_each_member() {
    let _hdf5 = children::writing_hdf5();
    // `batch_seeds` on a HiGOC ([cvae]) train spec: one batched run for the setting's two
    // seeds, and each trial's result is the planner comparison on its own member run, what
    // `subgoal plan` on that run measures.
    let dir = Scratch::new("sweep", "higoc-batch");
    // (No collect seed: the members share the first seed's, which the rerun must see.)
    let base = write(
        &dir,
        "higoc.toml",
        &higoc_base().replace("steps = 4000, seed = 1", "steps = 4000"),
    );
    let spec = write(
        &dir,
        "spec.toml",
        &format!(
            "base = {:?}\nmetric = \"higoc.success_rate\"\nseeds = [0, 1]\nbatch_seeds = true\n\
             [axes]\n\"agent.config.expectile\" = [0.7]\n",
            base.display().to_string()
        ),
    );
    let sweep = Sweep::create(&spec, &dir.join("sweep")).unwrap();
    let p = sweep.run_local(1, true).unwrap();
    assert_eq!((p.done, p.failed), (2, 0));
    let names = sweep.spec.metric_names(&sweep.trials).unwrap();
    for (t, names) in sweep.trials.iter().zip(&names) {
        let TrialState::Done(result) = sweep.state(t) else {
            panic!("trial {} not done", t.id)
        };
        assert_eq!(result.batched_seeds, [0, 1], "trial {}", t.label());
        assert_eq!(
            result.metrics.keys().collect::<Vec<_>>(),
            names.iter().collect::<Vec<_>>()
        );
        let run = sweep.trial_dir(t).join("run");
        assert!(run.join("cvae").exists() && run.join("dataset.hdf5").exists());
        let alone = subgoal::higoc::plan_run(&subgoal::higoc::PlanOptions {
            run,
            out: Some(dir.join(format!("plan-{}", t.seed))),
            quiet: true,
            ..Default::default()
        })
        .unwrap();
        for row in &alone.rows {
            let key = format!("{}.success_rate", row.method);
            assert_eq!(
                result.metrics[&key],
                row.success_rate,
                "trial {}: {key}",
                t.label()
            );
        }
    }
    // Stopped while planning with a member that the group had trained and moved into its
    // trial (its result not yet written): the rerun plans with that run again, without
    // training the group again.
    let t = &sweep.trials[1];
    let TrialState::Done(before) = sweep.state(t) else {
        panic!("done")
    };
    std::fs::remove_file(sweep.trial_dir(t).join("result.json")).unwrap();
    let history = std::fs::read(sweep.trial_dir(t).join("run/metrics.jsonl")).unwrap();
    let again = Sweep::create(&spec, &dir.join("sweep")).unwrap();
    let p = again.run_local(1, true).unwrap();
    assert_eq!((p.done, p.failed), (2, 0));
    let TrialState::Done(after) = again.state(t) else {
        panic!("done again")
    };
    // (Wall times aside: they are measured again.)
    let planned = |m: &std::collections::BTreeMap<String, f64>| -> Vec<(String, f64)> {
        m.iter()
            .filter(|(k, _)| !k.ends_with("wall_s"))
            .map(|(k, v)| (k.clone(), *v))
            .collect()
    };
    assert_eq!(planned(&after.metrics), planned(&before.metrics));
    assert_eq!(after.batched_seeds, [0, 1]);
    assert_eq!(
        std::fs::read(again.trial_dir(t).join("run/metrics.jsonl")).unwrap(),
        history,
        "not trained again"
    );
    // Both stopped so (a stop's attempt is not counted): the rerun's seed group finds both
    // runs trained and trains nothing.
    let histories: Vec<Vec<u8>> = again
        .trials
        .iter()
        .map(|t| {
            let dir = again.trial_dir(t);
            std::fs::remove_file(dir.join("result.json")).unwrap();
            let file = dir.join("attempts.json");
            let mut a: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
            a["attempts"] = 0.into();
            std::fs::write(&file, a.to_string()).unwrap();
            std::fs::read(dir.join("run/metrics.jsonl")).unwrap()
        })
        .collect();
    let third = Sweep::create(&spec, &dir.join("sweep")).unwrap();
    let p = third.run_local(1, true).unwrap();
    let states: Vec<_> = third.trials.iter().map(|t| third.state(t)).collect();
    assert_eq!(p.done, 2, "{states:?}");
    for (t, history) in third.trials.iter().zip(histories) {
        let TrialState::Done(r) = third.state(t) else {
            panic!("done")
        };
        assert_eq!(r.batched_seeds, [0, 1]);
        assert_eq!(
            std::fs::read(third.trial_dir(t).join("run/metrics.jsonl")).unwrap(),
            history,
            "trial {} not trained again",
            t.label()
        );
    }
}

#[test]
fn a_plan_sweep_evaluates_its_trials_together_as_they_would_run_alone() {
    let _hdf5 = children::writing_hdf5();
    // A tiny HiGOC run, then 3 planner settings × 2 seeds on it: the worker runs all six
    // trials' episodes side by side, and every trial measures what `subgoal plan` with
    // the same settings and seed measures alone.
    let dir = Scratch::new("sweep", "plan");
    let config = write(&dir, "higoc.toml", &higoc_base());
    let run = dir.join("run");
    subgoal::train::train(&subgoal::train::TrainOptions {
        config: Some(config),
        out: run.clone(),
        quiet: true,
        ..Default::default()
    })
    .unwrap();
    let spec = write(
        &dir,
        "spec.toml",
        &format!(
            "kind = \"plan\"\nrun = {:?}\nmetric = \"higoc.success_rate\"\nseeds = [0, 3]\n[axes]\n\
             \"planner.cem.samples\" = [8, 16]\n\"planner.replan_radius\" = [0.3]\n\"planner.patience\" = [20, 40]\n",
            run.display().to_string()
        ),
    );
    let out = dir.join("sweep");
    let sweep = Sweep::create(&spec, &out).unwrap();
    assert_eq!(sweep.trials.len(), 8);
    let p = sweep.run_local(1, true).unwrap();
    assert_eq!((p.done, p.failed, p.pending), (8, 0, 0));
    let loaded = subgoal::higoc::HigocRun::open(
        &run,
        None,
        None,
        subgoal::nn::device::DeviceChoice::Cpu,
        true,
    )
    .unwrap();
    let mut planned = 0.0;
    for t in sweep.trials.iter().take(3) {
        let TrialState::Done(result) = sweep.state(t) else {
            panic!("trial {} not done", t.id)
        };
        let text = toml::to_string(&t.config).unwrap();
        let cfg = subgoal::train::config::ExperimentConfig::parse(&text, &spec).unwrap();
        let alone = loaded
            .evaluate(&cfg.planner.unwrap(), t.seed, true)
            .unwrap();
        for row in &alone.rows {
            for (metric, value) in [
                ("success_rate", row.success_rate),
                ("plans_per_episode", row.plans_per_episode),
            ] {
                let key = format!("{}.{metric}", row.method);
                assert_eq!(result.metrics[&key], value, "trial {}: {key}", t.label());
            }
        }
        planned += result.metrics["higoc.plans_per_episode"];
    }
    assert!(planned > 0.0, "the trials planned");
    // Every trial recorded exactly the metrics `metric_names` predicts from its config.
    let names = sweep.spec.metric_names(&sweep.trials).unwrap();
    for (t, names) in sweep.trials.iter().zip(&names) {
        let TrialState::Done(result) = sweep.state(t) else {
            panic!("trial {} not done", t.id)
        };
        assert_eq!(
            result.metrics.keys().collect::<Vec<_>>(),
            names.iter().collect::<Vec<_>>(),
            "trial {}",
            t.label()
        );
    }
    let r = report::build(&sweep);
    assert_eq!(r.rows.len(), 4);
    assert_eq!(r.rows.iter().filter(|row| row.best).count(), 1);
    // HiGOC trials' `flat` is the goal-conditioned low level: the report says so, and which
    // agent a margin is taken against.
    assert_eq!(r.note(), Some(subgoal::higoc::report::FLAT_BASELINE_NOTE));
    r.write(&sweep).unwrap();
    let md = std::fs::read_to_string(sweep.dir.join("report.md")).unwrap();
    assert!(md.contains(subgoal::higoc::report::FLAT_BASELINE_NOTE));
}

fn row(
    settings: serde_json::Value,
    metric: Option<(f64, f64)>,
    done: usize,
    total: usize,
) -> report::SettingRow {
    let settings: std::collections::BTreeMap<String, serde_json::Value> =
        serde_json::from_value(settings).unwrap();
    report::SettingRow {
        setting_id: format!("{settings:?}"),
        setting: format!("{settings:?}"),
        settings,
        seeds_done: done,
        seeds_total: total,
        metrics: metric
            .into_iter()
            .map(|m| ("score".to_string(), m))
            .collect(),
        best: false,
    }
}

/// `sweep table`: settings of several sweeps pivoted into agents × datasets, with short
/// labels, partial and missing cells marked, and errors for ambiguous or unknown input.
#[test]
fn sweep_tables_pivot_two_axes_across_sweeps() {
    use serde_json::json;
    use subgoal::sweep::pivot::{pivot, value_label};
    assert_eq!(
        value_label(&json!("runs/hopper/medium-replay.hdf5")),
        "medium-replay"
    );
    assert_eq!(
        value_label(&json!({"kind": "awr", "config": {"bootstrap_w": 0.05}})),
        "awr, config.bootstrap_w=0.05"
    );
    assert_eq!(value_label(&json!(3000)), "3000");
    let report = |rows| report::SweepReport {
        metric: "score".into(),
        rows,
        missing: Vec::new(),
    };
    let fast = report(vec![
        row(
            json!({"agent": {"kind": "bc"}, "dataset.path": "d/medium.hdf5"}),
            Some((33.0, 0.7)),
            3,
            3,
        ),
        row(
            json!({"agent": {"kind": "bc"}, "dataset.path": "d/expert.hdf5"}),
            Some((74.1, 34.7)),
            3,
            3,
        ),
    ]);
    assert_eq!(fast.note(), None, "no HiGOC rows, nothing to say");
    let slow = report(vec![
        row(
            json!({"agent": {"kind": "cql"}, "dataset.path": "d/medium.hdf5"}),
            Some((29.3, 1.6)),
            3,
            3,
        ),
        row(
            json!({"agent": {"kind": "cql"}, "dataset.path": "d/expert.hdf5"}),
            Some((64.5, 0.0)),
            1,
            3,
        ),
        row(
            json!({"agent": {"kind": "cql"}, "dataset.path": "d/random.hdf5"}),
            None,
            0,
            3,
        ),
    ]);
    let reports = vec![("fast".into(), fast), ("slow".into(), slow)];
    let t = pivot(&reports, "agent", "dataset.path", "score").unwrap();
    assert_eq!(t.rows, ["bc", "cql"]);
    assert_eq!(t.cols, ["medium", "expert", "random"]);
    let md = t.markdown(1);
    assert!(md.contains("| bc | 33.0 ± 0.7 | 74.1 ± 34.7 | — |"), "{md}");
    assert!(md.contains("| cql | 29.3 ± 1.6 | 64.5 (1/3) | — |"), "{md}");

    let e = pivot(&reports, "agent", "train.steps", "score")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("`train.steps`") && e.contains("dataset.path"),
        "{e}"
    );
    let e = pivot(&reports, "agent", "dataset.path", "return")
        .unwrap_err()
        .to_string();
    assert!(e.contains("`return`"), "{e}");
    // The fix lists the metrics the trials do record, and calls the folder a sweep.
    assert!(
        e.contains("one of: score") && e.starts_with("sweep: "),
        "{e}"
    );
    // Another axis varying puts two settings in one cell.
    let clash = vec![(
        "x".into(),
        report(vec![
            row(
                json!({"agent": "bc", "dataset.path": "m", "lr": 1}),
                Some((1.0, 0.0)),
                1,
                1,
            ),
            row(
                json!({"agent": "bc", "dataset.path": "m", "lr": 2}),
                Some((2.0, 0.0)),
                1,
                1,
            ),
        ]),
    )];
    let e = pivot(&clash, "agent", "dataset.path", "score")
        .unwrap_err()
        .to_string();
    assert!(e.contains("share the cell"), "{e}");
}

/// The `metrics.jsonl` files under `dir`, at any depth.
fn metrics_files(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if path.is_dir() {
            out.extend(metrics_files(&path));
        } else if path.file_name().is_some_and(|n| n == "metrics.jsonl") {
            out.push(path);
        }
    }
    out
}

/// A 3000-step base config for the Ctrl-C sweeps: `BASE`'s offline IQL, or an online TD3.
fn long_base(online: bool) -> String {
    if online {
        return r#"[env]
name = "inverted-pendulum"
[online]
algorithm = "td3"
warmup = 100
[online.td3]
actor = { hidden = [8] }
critic = { hidden = [8] }
[train]
steps = 3000
batch_size = 16
log_every = 5
eval_every = 0
eval_episodes = 1
checkpoint_every = 100000
"#
        .into();
    }
    // No collect seed: a seed group's members share the first seed's (what their configs
    // record), which the resume must see as the trials' own.
    BASE.replace("steps = 10\n", "steps = 3000\n")
        .replace("checkpoint_every = 10\n", "checkpoint_every = 100000\n")
        .replace(
            "collect = { steps = 1500, seed = 1 }",
            "collect = { steps = 1500 }",
        )
}

/// Ctrl-C while the second setting of a four-trial sweep of `base` (`extra` in its spec)
/// trains: the sweep exits 130, the trials it stopped keep a checkpoint of the step they were
/// on (none was scheduled) and no attempt is counted, no later trial starts; the rerun
/// resumes them from that step and their results and agents are those of a sweep never
/// stopped.
fn ctrl_c_sweep(tag: &str, base: &str, extra: &str, axes: &str, per_setting: usize) {
    let dir = Scratch::new("sweep", tag);
    let online = base.contains("[online]");
    let base = write(&dir, "base.toml", base);
    let mut spec = spec_text(
        &base,
        &format!("{extra}[axes]\n\"train.batch_size\" = [8, 16]\n{axes}"),
    );
    if online {
        // (Inverted pendulum has no normalised score.)
        spec = spec.replace("metric = \"score\"", "metric = \"return\"");
    }
    let spec = write(&dir, "spec.toml", &spec);
    let out = dir.join("sweep");
    // The first setting is done and a run of the second has logged a training step (an
    // online run logs episodes from its warm-up on, before it trains).
    let second_trains = || {
        let Ok(s) = Sweep::open(&out) else {
            return false;
        };
        let done: Vec<_> = s
            .trials
            .iter()
            .filter(|t| matches!(s.state(t), TrialState::Done(_)))
            .map(|t| s.trial_dir(t))
            .collect();
        done.len() == per_setting
            && metrics_files(&out).iter().any(|m| {
                !done.iter().any(|d| m.starts_with(d))
                    && std::fs::read_to_string(m).is_ok_and(|m| {
                        m.lines()
                            .filter(|l| l.contains(r#""kind":"train""#))
                            .count()
                            >= 2
                    })
            })
    };
    let (status, stderr) = {
        let _children = children::spawning();
        let args = [
            "sweep",
            "run",
            "--jobs",
            "1",
            "--spec",
            spec.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        children::interrupt_when(
            &args,
            &dir.join("stderr.txt"),
            second_trains,
            std::time::Duration::from_secs(300),
        )
    };
    assert_eq!(status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("sweep run"), "{stderr}");
    let sweep = Sweep::open(&out).unwrap();
    let p = sweep.progress();
    assert_eq!(
        (p.done, p.failed, p.pending),
        (per_setting, 0, sweep.trials.len() - per_setting),
        "{p:?}"
    );
    let stopped: Vec<_> = sweep
        .trials
        .iter()
        .filter(|t| {
            !matches!(sweep.state(t), TrialState::Done(_))
                && sweep.trial_dir(t).join("attempts.json").exists()
        })
        .collect();
    assert_eq!(stopped.len(), per_setting, "no trial started after Ctrl-C");
    // Where each stopped trial's checkpoint is: its own run, or its member run in its
    // seed group or (`batch_settings`) its settings group.
    let checkpoint = |t: &subgoal::sweep::spec::Trial| {
        let groups = out.join("groups");
        [
            sweep.trial_dir(t).join("run/checkpoint"),
            groups
                .join(t.setting_id())
                .join(format!("seed-{}/checkpoint", t.seed)),
            groups
                .join(t.shared_settings_id())
                .join(format!("trial-{}/checkpoint", t.id)),
        ]
        .into_iter()
        .find(|c| c.exists())
        .unwrap_or_else(|| panic!("trial {}: no checkpoint", t.id))
    };
    let mut steps = Vec::new();
    let mut histories = Vec::new();
    for t in &stopped {
        let TrialState::Pending(a) = sweep.state(t) else {
            panic!("trial {} is pending", t.id)
        };
        assert_eq!(a.attempts, 0, "a Ctrl-C is not a failed attempt");
        assert!(
            a.last_error
                .as_deref()
                .is_some_and(|e| e.contains("interrupted")),
            "{a:?}"
        );
        let step = subgoal::train::checkpoint::load_state(&checkpoint(t))
            .unwrap()
            .step;
        assert!(step > 0 && step < 3000, "{step}");
        steps.push(step);
        let run = checkpoint(t).parent().unwrap().to_path_buf();
        histories.push(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap());
    }

    let _hdf5 = children::writing_hdf5();
    let again = Sweep::create(&spec, &out).unwrap();
    let p = again.run_local(1, true).unwrap();
    assert_eq!((p.done, p.failed), (again.trials.len(), 0));
    let reference = Sweep::create(&spec, &dir.join("reference")).unwrap();
    reference.run_local(1, true).unwrap();
    for ((t, step), before) in stopped.iter().zip(steps).zip(histories) {
        // Resumed, not retrained: its history starts with the stopped attempt's lines, byte
        // for byte (their `steps_per_s` are wall-clock times a retraining would not repeat),
        // the last of them the step it stopped at.
        let run = again.trial_dir(t).join("run");
        let history = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        assert!(history.starts_with(&before), "trial {}: {history}", t.id);
        let logged: Vec<u64> = history
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                    .as_u64()
                    .unwrap()
            })
            .collect();
        assert!(logged.contains(&step), "{step} in {logged:?}");
        assert!(logged.windows(2).all(|w| w[0] <= w[1]), "{logged:?}");
        let result = |s: &Sweep| {
            let TrialState::Done(r) = s.state(t) else {
                panic!("trial {} not done", t.id)
            };
            r.metrics
        };
        assert_eq!(
            result(&again),
            result(&reference),
            "trial {}'s result",
            t.id
        );
        let norms = |s: &Sweep| {
            subgoal::agents::registry::load_checkpoint(
                &s.trial_dir(t).join("run/checkpoint"),
                &burn::tensor::Device::flex(),
            )
            .unwrap()
            .param_norms()
        };
        assert_eq!(norms(&again), norms(&reference), "trial {}'s agent", t.id);
    }
}

#[test]
fn ctrl_c_stops_a_sweep_and_the_rerun_resumes_the_stopped_trial() {
    ctrl_c_sweep("ctrl-c", &long_base(false), "", "", 1);
}

#[test]
fn ctrl_c_stops_a_batched_seed_group_and_the_rerun_resumes_it() {
    ctrl_c_sweep(
        "ctrl-c-grouped",
        &long_base(false),
        "batch_seeds = true\n",
        "",
        2,
    );
}

/// The same for a group of settings (two expectiles × two seeds per batch size).
#[test]
fn ctrl_c_stops_a_batched_settings_group_and_the_rerun_resumes_it() {
    ctrl_c_sweep(
        "ctrl-c-settings",
        &long_base(false),
        "batch_settings = true\n",
        "\"agent.config.expectile\" = [0.7, 0.9]\n",
        4,
    );
}

#[test]
fn ctrl_c_stops_an_online_sweep_and_the_rerun_resumes_the_stopped_trial() {
    ctrl_c_sweep("ctrl-c-online", &long_base(true), "", "", 1);
}

/// An online TD3 seed group (its members in lockstep, one batched model) stopped by Ctrl-C
/// resumes as one: every member stopped at the same step.
#[test]
fn ctrl_c_stops_an_online_seed_group_and_the_rerun_resumes_it() {
    ctrl_c_sweep(
        "ctrl-c-online-grouped",
        &long_base(true),
        "batch_seeds = true\n",
        "",
        2,
    );
}

/// `batch_seeds` on an online TD3 or HIRO sweep trains each setting's seeds side by side in
/// lockstep (`train::lockstep`), with the results of separate trials; online trials under
/// `batch_settings` run alone.
#[test]
fn online_seed_groups_give_the_results_of_separate_trials() {
    let _hdf5 = children::writing_hdf5();
    let td3 = long_base(true).replace("steps = 3000", "steps = 300");
    let hiro = td3.replace(
        "algorithm = \"td3\"\nwarmup = 100\n[online.td3]\nactor = { hidden = [8] }\ncritic = { hidden = [8] }\n",
        "algorithm = \"hiro\"\nwarmup = 100\n[online.hiro]\ngoal_dims = [0, 1]\n\
         goal_bounds = [1.0, 0.2]\nlow_buffer = 5000\nhigh_buffer = 1000\n\
         low = { actor = { hidden = [8] }, critic = { hidden = [8] } }\n\
         high = { actor = { hidden = [8] }, critic = { hidden = [8] } }\n",
    );
    assert!(hiro.contains("hiro"), "the HIRO base");
    for (kind, base_text) in [("td3", td3), ("hiro", hiro)] {
        let dir = Scratch::new("sweep", &format!("online-groups-{kind}"));
        let base = write(&dir, "base.toml", &base_text);
        let [alone, grouped, settings, _] = sweeps_by_way(
            &dir,
            &base,
            "seeds = [0, 1]\n[axes]\n\"train.batch_size\" = [8, 16]\n",
            "",
        );
        assert_eq!(
            grouped.batched_groups(),
            [2, 2],
            "{kind}: one model per setting"
        );
        assert!(
            settings.batched_groups().is_empty(),
            "{kind}: online settings run alone"
        );
        assert_eq!(alone.run_local(1, true).unwrap().done, 4);
        assert_eq!(grouped.run_local(1, true).unwrap().done, 4);
        for t in &alone.trials {
            let TrialState::Done(a) = alone.state(t) else {
                panic!("{kind}: trial {} not done", t.id)
            };
            let TrialState::Done(g) = grouped.state(t) else {
                panic!("{kind}: trial {} not done in the grouped sweep", t.id)
            };
            assert_eq!(a.metrics, g.metrics, "{kind}: trial {}", t.id);
            let run = |s: &Sweep| s.trial_dir(t).join("run");
            let history = |s: &Sweep| {
                let text = std::fs::read_to_string(run(s).join("metrics.jsonl")).unwrap();
                text.lines()
                    .map(|l| {
                        let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                        v.as_object_mut().unwrap().remove("env_steps_per_s");
                        v.as_object_mut().unwrap().remove("elapsed_s");
                        v
                    })
                    .collect::<Vec<_>>()
            };
            assert_eq!(
                history(&alone),
                history(&grouped),
                "{kind}: trial {}'s history",
                t.id
            );
            let timing = std::fs::read_to_string(run(&grouped).join("timing.json")).unwrap();
            assert!(
                timing.contains("\"lockstep_members\": 2"),
                "{kind}: trial {} in lockstep: {timing}",
                t.id
            );
        }
    }
}

/// A sweep folder whose finished trials ran with another base config refuses a spec with a
/// different base (same axis settings, so the same ids: the old results would be reused as
/// the new spec's), naming the key that differs; `--force` (`create_with(.., true)`) reuses
/// them; before any trial finished, the base may change freely.
#[test]
fn a_changed_base_config_does_not_reuse_finished_results() {
    let dir = Scratch::new("sweep", "base-change");
    let axes = "[axes]\n\"agent.config.expectile\" = [0.7, 0.9]\n";
    let base = write(&dir, "base.toml", BASE);
    let spec = write(&dir, "spec.toml", &spec_text(&base, axes));
    let out = dir.join("out");
    let sweep = Sweep::create(&spec, &out).unwrap();
    write(&dir, "base.toml", &BASE.replace("steps = 10", "steps = 20"));
    // Nothing finished yet: the new base is taken.
    Sweep::create(&spec, &out).unwrap();
    let trial = sweep.trial_dir(&sweep.trials[0]);
    std::fs::create_dir_all(&trial).unwrap();
    std::fs::write(trial.join("result.json"), "{}").unwrap();
    write(&dir, "base.toml", &BASE.replace("steps = 10", "steps = 30"));
    let err = Sweep::create(&spec, &out)
        .err()
        .expect("refused")
        .to_string();
    assert!(
        err.contains("`train.steps`") && err.contains("--force") && err.contains("new --out"),
        "{err}"
    );
    let kept = std::fs::read_to_string(out.join("base.toml")).unwrap();
    assert!(
        kept.contains("steps = 20"),
        "the folder's base stays: {kept}"
    );
    Sweep::create_with(&spec, &out, true).unwrap();
    let kept = std::fs::read_to_string(out.join("base.toml")).unwrap();
    assert!(kept.contains("steps = 30"), "{kept}");
}

/// `sweep run --set`: the override reaches every trial's config and the folder's base.toml
/// (a later run without it is a changed base); a misspelt key is refused naming the flag.
#[test]
fn sweep_sets_change_the_base_of_every_trial() {
    let dir = Scratch::new("sweep", "sets");
    let base = write(&dir, "base.toml", BASE);
    let spec = write(
        &dir,
        "s.toml",
        &spec_text(&base, "[axes]\n\"train.batch_size\" = [16, 32]\n"),
    );
    let out = dir.join("sweep");
    let sets = vec!["train.steps=7".to_string()];
    let sweep = Sweep::create_with_sets(&spec, &out, false, &sets).unwrap();
    assert_eq!(sweep.trials.len(), 4);
    for t in &sweep.trials {
        assert_eq!(t.config["train"]["steps"].as_integer(), Some(7), "{}", t.id);
    }
    let saved: toml::Table = std::fs::read_to_string(out.join("base.toml"))
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(saved["train"]["steps"].as_integer(), Some(7));
    let Err(e) =
        Sweep::create_with_sets(&spec, &dir.join("other"), false, &["train.stpes=7".into()])
    else {
        panic!("a misspelt key")
    };
    assert!(e.to_string().contains("stpes"), "{e}");
}
