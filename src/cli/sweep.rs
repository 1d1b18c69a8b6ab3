//! `subgoal sweep …`: run, report, table, task (Slurm array tasks) and the other sweep
//! subcommands.

use super::whole;
use clap::Subcommand;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum SweepCommand {
    /// Run every missing or failed trial of a sweep spec (configs/sweeps/), then report.
    Run {
        #[arg(long)]
        spec: PathBuf,
        /// Sweep folder: trials/, report.md, report.csv, report.json, plots/.
        #[arg(long)]
        out: PathBuf,
        /// Where the trials run: threads here, or a Slurm job array.
        #[arg(long, value_enum, default_value_t = SweepBackend::Local)]
        backend: SweepBackend,
        /// Local worker threads (0: one per core).
        #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = whole::<usize>)]
        jobs: usize,
        /// Override one setting of the spec's base config for every trial (repeatable):
        /// --set train.steps=2000
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Run into a folder whose finished trials used another base config, keeping their
        /// results for the same settings (otherwise that is an error).
        #[arg(long)]
        force: bool,
    },
    /// Aggregate a sweep folder: a table per setting (mean ± std over seeds), CSV, JSON, plots.
    Report { dir: PathBuf },
    /// One metric of one or more sweep folders as a table: one axis down, one across
    /// (e.g. agents × datasets), mean ± std over seeds.
    Table {
        /// Sweep folders (their settings are pooled).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The axis down the table (a swept key, e.g. `agent`).
        #[arg(long)]
        rows: String,
        /// The axis across (e.g. `dataset.path`).
        #[arg(long)]
        cols: String,
        /// The metric (default: the first sweep's ranking metric).
        #[arg(long)]
        metric: Option<String>,
        #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = whole::<usize>)]
        decimals: usize,
        /// Also write the Markdown table here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// One Slurm array task (written into the job script by `sweep run --backend slurm`).
    Task {
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        list: PathBuf,
        #[arg(long, allow_negative_numbers = true, value_parser = whole::<usize>)]
        task: usize,
    },
}

pub fn sweep(command: SweepCommand) -> anyhow::Result<()> {
    use subgoal::sweep::{Sweep, report, slurm};
    match command {
        SweepCommand::Run {
            spec,
            out,
            backend,
            jobs,
            sets,
            force,
        } => {
            let _lock = subgoal::train::lock::lock_folder(&out, "sweep run")?;
            let sweep = Sweep::create_with_sets(&spec, &out, force, &sets)?;
            let before = sweep.progress();
            println!(
                "sweep {}: {} trials ({} done, {} failed for good, {} to run) on {backend}",
                out.display(),
                before.total,
                before.done,
                before.failed,
                before.pending
            );
            let p = match backend {
                SweepBackend::Local => {
                    let groups = sweep.batched_groups();
                    if !groups.is_empty() {
                        let list: Vec<String> = groups.iter().map(usize::to_string).collect();
                        println!(
                            "  batched: {} of the {} trials to run train as {} batched model{} \
                             ({} members)",
                            groups.iter().sum::<usize>(),
                            before.pending,
                            groups.len(),
                            if groups.len() == 1 { "" } else { "s" },
                            list.join(", ")
                        );
                    }
                    subgoal::interrupt::install();
                    sweep.run_local(jobs, false)?
                }
                SweepBackend::Slurm => {
                    let spec = &sweep.spec.spec;
                    if spec.batch_seeds || spec.batch_settings {
                        // Each array task runs one trial: there is no group to batch.
                        eprintln!(
                            "warning: batch_seeds / batch_settings batch the local backend's \
                             trials; each Slurm array task trains its trial alone"
                        );
                    }
                    slurm::run_slurm(&sweep, false)?
                }
            };
            let r = report::build(&sweep);
            r.write(&sweep)?;
            print!("{}", r.table().render());
            if let Some(note) = r.note() {
                println!("{note}");
            }
            println!(
                "{} of {} trials done, {} failed, {} pending; report: {}",
                p.done,
                p.total,
                p.failed,
                p.pending,
                out.join("report.md").display()
            );
            if let Some(hint) = sweep.missing_hint(&p) {
                anyhow::bail!("{hint}");
            }
        }
        SweepCommand::Table {
            dirs,
            rows,
            cols,
            metric,
            decimals,
            out,
        } => {
            let reports = dirs
                .iter()
                .map(|d| Ok((d.clone(), report::build(&Sweep::open(d)?))))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let metric = metric.unwrap_or_else(|| reports[0].1.metric.clone());
            let table = subgoal::sweep::pivot::pivot(&reports, &rows, &cols, &metric)?;
            let md = table.markdown(decimals);
            print!("{md}");
            if !md.ends_with('\n') {
                println!();
            }
            if let Some(out) = out {
                subgoal::files::write_atomic(&out, md.as_bytes())?;
            }
        }
        SweepCommand::Report { dir } => {
            let sweep = Sweep::open(&dir)?;
            let r = report::build(&sweep);
            let files = r.write(&sweep)?;
            print!("{}", r.table().render());
            if let Some(note) = r.note() {
                println!("{note}");
            }
            for m in &r.missing {
                println!(
                    "missing {} ({}, seed {}): {}",
                    m.id, m.setting, m.seed, m.reason
                );
            }
            for f in files {
                println!("wrote {}", f.display());
            }
        }
        SweepCommand::Task { out, list, task } => {
            let sweep = Sweep::open(&out)?;
            subgoal::interrupt::install();
            slurm::run_task(&sweep, &list, task)?;
        }
    }
    Ok(())
}

/// `sweep run --backend`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SweepBackend {
    Local,
    Slurm,
}

impl std::fmt::Display for SweepBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Local => "local",
            Self::Slurm => "slurm",
        })
    }
}
