//! `subgoal demo`: HiGOC end to end on the embedded default
//! (`configs/maze2d/higoc_iql.toml`): collect a maze2d-medium dataset, train the subgoal
//! CVAE and a goal-conditioned IQL low level, compare flat / HiGOC / distance-HiGOC, and
//! write the table, `report.md`, `report.json` and path plots.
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
    let mut root: toml::Table = DEFAULT_CONFIG.parse().map_err(|e| Error::Config {
        path: PathBuf::from("configs/maze2d/higoc_iql.toml"),
        line: None,
        message: format!("the embedded demo config does not parse: {e}"),
        fix: "report this as a bug".into(),
    })?;
    set_dotted(&mut root, "train.seed", toml::Value::Integer(seed as i64))?;
    if quick {
        for &(key, value) in QUICK {
            set_dotted(&mut root, key, toml::Value::Integer(value))?;
        }
    }
    Ok(toml::to_string_pretty(&root).expect("a TOML table serialises"))
}

/// Runs the demo into `opts.out` (`experiment.toml`, `run/`, the report files).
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
    crate::report::write_atomic(&config, text.as_bytes())?;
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
        train_demo(opts, config, &run, resume)?;
    }
    plan_run(&PlanOptions {
        run,
        out: Some(out.clone()),
        plots: 3,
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
