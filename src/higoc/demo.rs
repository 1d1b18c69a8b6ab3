//! `subgoal demo`: HiGOC end to end on the embedded default
//! (`configs/maze2d/higoc_iql.toml`): collect a maze2d-medium dataset, train the subgoal
//! CVAE and a goal-conditioned IQL low level, train the task-trained flat IQL baseline on the
//! same data (`configs/maze2d/iql.toml`, as many updates, the same seed: the agent a
//! "HiGOC − flat" margin is taken against, as in seed 000's tables), compare it with the
//! goal-conditioned low level alone, HiGOC and distance-HiGOC, and write the table,
//! `report.md`, `report.json` and path plots.
//!
//! `--quick` shrinks every stage (data, CVAE epochs, low-level steps, episodes) so the whole
//! pipeline runs in about a minute; its numbers show that the pipeline works, not what HiGOC
//! reaches. Rerunning into the same folder continues the earlier run (`--resume` semantics)
//! instead of overwriting it.

use super::report::PlanReport;
use super::{PlanOptions, plan_run};
use crate::error::{Error, Result};
use crate::train::config::set_dotted;
use crate::train::{TrainOptions, checkpoint, train};
use std::path::{Path, PathBuf};

/// The demo's experiment config, embedded so a fresh binary needs no files.
pub const DEFAULT_CONFIG: &str = include_str!("../../configs/maze2d/higoc_iql.toml");

/// The flat agent trained on the task's own reward that the demo's margins are taken against.
pub const BASELINE_CONFIG: &str = include_str!("../../configs/maze2d/iql.toml");

/// Where in the demo folder the baseline trains.
pub const BASELINE_DIR: &str = "flat-iql";

#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub out: PathBuf,
    pub quick: bool,
    pub seed: u64,
    /// `--set KEY=VALUE` overrides of the demo's experiment config (after `--quick`).
    pub sets: Vec<String>,
    pub quiet: bool,
}

/// `--quick` overrides, as (dotted key, value).
const QUICK: &[(&str, i64)] = &[
    ("dataset.collect.steps", 200_000),
    ("cvae.epochs", 5),
    ("cvae.max_steps_per_epoch", 40),
    ("train.steps", 3_000),
    ("train.eval_episodes", 4),
    ("planner.episodes", 5),
];

/// The demo's config text: the embedded default with the seed and (quick) overrides.
pub fn demo_config(quick: bool, seed: u64) -> Result<String> {
    let mut root = parse_table(DEFAULT_CONFIG, "configs/maze2d/higoc_iql.toml")?;
    set_dotted(&mut root, "train.seed", toml::Value::Integer(seed as i64))?;
    if quick {
        for &(key, value) in QUICK {
            set_dotted(&mut root, key, toml::Value::Integer(value))?;
        }
    }
    Ok(toml::to_string_pretty(&root).expect("a TOML table serialises"))
}

fn parse_table(text: &str, what: &str) -> Result<toml::Table> {
    text.parse().map_err(|e| Error::Config {
        path: PathBuf::from(what),
        line: None,
        message: format!("does not parse: {e}"),
        fix: "report this as a bug".into(),
    })
}

/// The baseline's config text for the demo config `demo`: the embedded flat IQL on the demo's
/// env and data (the dataset the demo's run collects, `run/dataset.hdf5`, unless the demo
/// reads a file) with the demo's seed, update count, batch size and evaluation episodes.
pub fn baseline_config(demo: &str, run: &Path) -> Result<String> {
    let demo = parse_table(demo, "the demo's experiment.toml")?;
    let mut root = parse_table(BASELINE_CONFIG, "configs/maze2d/iql.toml")?;
    root.insert("env".into(), demo["env"].clone());
    let data = demo["dataset"].as_table().cloned().unwrap_or_default();
    let mut dataset = toml::Table::new();
    let path = match data.get("path") {
        Some(path) => path.clone(),
        None => toml::Value::String(run.join("dataset.hdf5").display().to_string()),
    };
    dataset.insert("path".into(), path);
    root.insert("dataset".into(), toml::Value::Table(dataset));
    let train = demo.get("train").and_then(toml::Value::as_table);
    for key in ["seed", "steps", "batch_size", "eval_episodes", "device"] {
        if let Some(v) = train.and_then(|t| t.get(key)) {
            set_dotted(&mut root, &format!("train.{key}"), v.clone())?;
        }
    }
    set_dotted(&mut root, "train.eval_every", toml::Value::Integer(0))?;
    Ok(toml::to_string_pretty(&root).expect("a TOML table serialises"))
}

/// Runs the demo into `opts.out` (`experiment.toml`, `run/`, `flat-iql/`, the report files).
pub fn run(opts: &DemoOptions) -> Result<PlanReport> {
    let out = &opts.out;
    std::fs::create_dir_all(out).map_err(|e| Error::Io {
        path: out.clone(),
        source: e,
    })?;
    let config = out.join("experiment.toml");
    let text = demo_config(opts.quick, opts.seed)?;
    let text = if opts.sets.is_empty() {
        text
    } else {
        let text = crate::train::config::apply_sets(&text, &opts.sets, &config)?;
        // Checked as `subgoal train` would check it, before anything trains.
        crate::train::config::ExperimentConfig::parse(
            &text,
            &crate::train::config::path_with_sets(&config, &opts.sets),
        )?;
        text
    };
    crate::files::write_atomic(&config, text.as_bytes())?;
    let run = out.join("run");
    let earlier = checkpoint::checkpoint_dir(&run);
    let resume = earlier.is_some();
    let mut trained = false;
    if let Some(dir) = &earlier {
        check_same_config(&run, &config)?;
        let (step, steps) = (
            checkpoint::load_state(dir)?.step,
            crate::train::config::ExperimentConfig::load(&config)?
                .train
                .steps,
        );
        trained = step >= steps;
        if !opts.quiet {
            eprintln!(
                "note: {} holds an earlier demo at step {step} of {steps}: {}; for a fresh demo \
                 pass another --out",
                out.display(),
                if trained {
                    "its trained run is planned with again"
                } else {
                    "its run is continued"
                }
            );
        }
    }
    if !trained {
        train_demo(opts, config.clone(), &run, resume)?;
    }
    let baseline = out.join(BASELINE_DIR);
    let baseline_cfg = out.join("baseline.toml");
    crate::files::write_atomic(&baseline_cfg, baseline_config(&text, &run)?.as_bytes())?;
    let earlier = checkpoint::checkpoint_dir(&baseline);
    if earlier.is_some() {
        check_same_config(&baseline, &baseline_cfg)?;
    }
    let done = match &earlier {
        Some(dir) => {
            checkpoint::load_state(dir)?.step
                >= crate::train::config::ExperimentConfig::load(&baseline_cfg)?
                    .train
                    .steps
        }
        None => false,
    };
    if !done {
        if !opts.quiet {
            eprintln!(
                "[demo] the task-trained flat baseline (flat IQL on the task's reward, the same                  data and updates) → {}",
                baseline.display()
            );
        }
        train_demo(opts, baseline_cfg, &baseline, earlier.is_some())?;
    }
    plan_run(&PlanOptions {
        run,
        out: Some(out.clone()),
        plots: 3,
        baseline: Some(baseline),
        quiet: opts.quiet,
        ..PlanOptions::default()
    })
}

/// Trains (or continues) the demo's run; a Ctrl-C says how to continue the demo.
fn train_demo(opts: &DemoOptions, config: PathBuf, run: &Path, resume: bool) -> Result<()> {
    train(&TrainOptions {
        config: Some(config),
        out: run.to_path_buf(),
        device: None,
        steps: None,
        resume,
        stop_after: None,
        quiet: opts.quiet,
        ..TrainOptions::default()
    })
    .map_err(|e| match e {
        // The demo continues its own run when it is run again.
        Error::Interrupted { what, .. } => Error::Interrupted {
            what,
            resume: format!(
                "subgoal demo --out {}{}{} (the same flags) continues it",
                opts.out.display(),
                if opts.quick { " --quick" } else { "" },
                if opts.seed != 0 {
                    format!(" --seed {}", opts.seed)
                } else {
                    String::new()
                }
            ),
        },
        e => e,
    })?;
    Ok(())
}

/// A folder holding a demo run made with other settings (e.g. `--quick` then a full demo)
/// is not silently mixed with this one.
fn check_same_config(run: &Path, config: &Path) -> Result<()> {
    let a = crate::train::config::ExperimentConfig::load(&run.join("config.toml"))?;
    let b = crate::train::config::ExperimentConfig::load(config)?;
    if a.resolved_toml()? != b.resolved_toml()? {
        return Err(Error::Config {
            path: run.to_path_buf(),
            line: None,
            message: "this folder holds a demo run made with other settings".into(),
            fix: "pass another --out (or the same --quick/--seed as before)".into(),
        });
    }
    Ok(())
}
