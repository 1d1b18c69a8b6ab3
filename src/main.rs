//! The `subgoal` command line.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use subgoal::env::{ENV_NAMES, make};
use subgoal::report::table::Table;

mod cli;
use cli::collect::{AntmazeVariantArg, check_dataset_input, collect, same_file};
use cli::sweep::{SweepCommand, sweep};

#[derive(Parser)]
#[command(
    name = "subgoal",
    version,
    about = "Hierarchical, goal-conditioned offline RL"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List every environment with its dimensions and reference semantics.
    Envs,
    /// HiGOC end to end on maze2d-medium: collect data, train the subgoal CVAE and a
    /// goal-conditioned IQL low level, compare flat vs HiGOC vs distance-HiGOC, write
    /// report.md, report.json and path plots to --out (≤ 10 min on two cores).
    Demo {
        #[arg(long, default_value = "runs/demo")]
        out: PathBuf,
        /// Every stage shrunk: about a minute; shows the pipeline, not HiGOC's numbers.
        #[arg(long)]
        quick: bool,
        #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = whole::<u64>)]
        seed: u64,
        /// Override one setting of the demo's experiment config (repeatable; after --quick):
        /// --set train.steps=10000
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// Random rollouts in every environment, with maze pictures (a quick install check).
    Tour {
        #[arg(long, default_value = "runs/tour")]
        out: PathBuf,
        /// Env steps per environment (at least 1).
        #[arg(long, default_value_t = 400, allow_negative_numbers = true, value_parser = at_least_one)]
        steps: usize,
        #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = whole::<u64>)]
        seed: u64,
    },
    /// Evaluate a trained HiGOC run (low level + CVAE): flat vs HiGOC vs distance-HiGOC (a --seeds run: every member and the mean ± std over seeds).
    Plan {
        /// Run folder of a `subgoal train` run whose config has a [cvae] section (or of `subgoal train --seeds` on one).
        #[arg(long)]
        run: PathBuf,
        /// Report folder (default: the run folder; RUN/plan-<env> with another --env).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Another goal env with the same dims (default: the run's env).
        #[arg(long)]
        env: Option<String>,
        /// Episodes per method (default: the run's planner.episodes).
        #[arg(long, allow_negative_numbers = true, value_parser = whole::<usize>)]
        episodes: Option<usize>,
        /// Comma-separated: flat,higoc,distance-higoc (default: the run's planner.methods).
        #[arg(long, value_delimiter = ',', value_enum)]
        methods: Option<Vec<subgoal::higoc::control::Method>>,
        /// cpu | wgpu | auto for the low level (default: the run's train.device).
        #[arg(long)]
        #[arg(value_enum)]
        device: Option<subgoal::nn::device::DeviceChoice>,
        /// cpu | wgpu | auto for the CEM planner (auto: a real GPU, else the CPU).
        #[arg(long, value_enum, default_value_t = subgoal::nn::device::DeviceChoice::Cpu)]
        planner_device: subgoal::nn::device::DeviceChoice,
        /// Seed of the episodes and plans (default: the run's train.seed).
        #[arg(long, allow_negative_numbers = true, value_parser = whole::<u64>)]
        seed: Option<u64>,
        /// Path plots per method (maze envs).
        #[arg(long, default_value_t = 3, allow_negative_numbers = true, value_parser = whole::<usize>)]
        plots: usize,
        /// Override one [planner] setting of the run (repeatable): --set planner.cem.samples=4096
        #[arg(long = "set", value_name = "planner.KEY=VALUE")]
        sets: Vec<String>,
        /// A flat run trained on the task's own reward (configs/<maze>/iql.toml): evaluated as
        /// the `task-trained` row, the baseline the margins are taken against (a --seeds
        /// folder pairs members by seed).
        #[arg(long)]
        baseline: Option<PathBuf>,
    },
    /// Make a dataset by D4RL's procedure (maze2d) or by policy rollouts, as D4RL HDF5.
    Collect {
        #[arg(long)]
        env: String,
        /// Number of rows, at least 1 (D4RL used 1M / 2M / 4M for maze2d umaze / medium / large).
        #[arg(long, allow_negative_numbers = true, value_parser = at_least_one)]
        steps: usize,
        #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = whole::<u64>)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// `random`, or a `subgoal train` run folder whose checkpoint acts; antmaze: the
        /// goal-reaching ant (`models/ant-reacher`, or a run of configs/antmaze/ant_reacher.toml).
        #[arg(long, default_value = "random")]
        policy: String,
        /// antmaze: how episodes pick start and goal (D4RL's datasets): `fixed` (umaze: origin
        /// to the evaluation goal), `diverse` (random start and goal cells), `play` (random
        /// start, hand-picked goal cells). Default: from the name (`-diverse`, `-play`), else fixed.
        #[arg(long, value_enum)]
        variant: Option<AntmazeVariantArg>,
        /// Gaussian action noise σ, finite and ≥ 0 (D4RL's noisy maze2d used 0.5).
        #[arg(long, allow_negative_numbers = true, value_parser = noise_sigma)]
        noise: Option<f64>,
        /// Replace `--out` if it exists (otherwise an existing file is an error).
        #[arg(long)]
        force: bool,
    },
    /// Inspect or refine offline datasets (D4RL HDF5 files or Minari folders).
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Train an agent from a TOML experiment config (see configs/).
    Train {
        /// Experiment config; with --resume the run's own config.toml is used.
        #[arg(long, required_unless_present = "resume")]
        config: Option<PathBuf>,
        /// Run folder: config.toml, metrics.jsonl, checkpoint/, plots/.
        #[arg(long)]
        out: PathBuf,
        /// cpu | wgpu | auto (overrides train.device).
        #[arg(long)]
        #[arg(value_enum)]
        device: Option<subgoal::nn::device::DeviceChoice>,
        /// Overrides train.steps.
        #[arg(long, allow_negative_numbers = true, value_parser = whole::<u64>)]
        steps: Option<u64>,
        /// Continue the run in --out from its checkpoint (Ctrl-C or SIGTERM stops a run with a checkpoint of the step it is on).
        #[arg(long)]
        resume: bool,
        /// Train these seeds (`0..8`, `0..=7` or `0,3,7`), one run folder per seed: OUT/seed-<s>/.
        /// Offline experiments (BC, IQL, TD3+BC, CQL, BCQ, AWR; HiGOC ones included) train them at once as one batched model;
        /// online TD3 and HIRO ones too, the members' runs in lockstep.
        #[arg(long)]
        seeds: Option<String>,
        /// With --seeds on an online experiment: train the seeds as separate runs, this many
        /// side by side (each on its config's env threads; the default: one batched model
        /// in lockstep).
        #[arg(long, value_parser = whole::<usize>)]
        jobs: Option<usize>,
        /// Override one config setting (repeatable; dotted keys, checked as the file is):
        /// --set train.steps=1000 --set agent.config.beta=3.0
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// Sweeps over config keys and seeds, locally or as a Slurm job array.
    Sweep {
        #[command(subcommand)]
        command: SweepCommand,
    },
    /// One series of several runs on one chart (e.g. TD3 against HIRO), with each run's last
    /// and best value.
    Compare {
        /// A run folder, as NAME=DIR (the legend's name) or DIR; repeat per run.
        #[arg(long = "run", required = true)]
        runs: Vec<String>,
        /// The series: a PNG name in RUN/plots/ (eval_return_mean, reward_per_episode,
        /// episode_return, train_<metric>, ...).
        #[arg(long, default_value = "eval_return_mean")]
        series: String,
        /// The chart (PNG).
        #[arg(long)]
        out: PathBuf,
    },
    /// Evaluate a run's checkpoint (a --seeds run: every member and the mean ± std over seeds); prints a table and JSON.
    Eval {
        /// Run folder written by `subgoal train` (or `subgoal train --seeds`).
        #[arg(long)]
        run: PathBuf,
        /// Episodes (default: the run's train.eval_episodes).
        #[arg(long, allow_negative_numbers = true, value_parser = whole::<usize>)]
        episodes: Option<usize>,
        /// cpu | wgpu | auto (default: the run's train.device).
        #[arg(long)]
        #[arg(value_enum)]
        device: Option<subgoal::nn::device::DeviceChoice>,
        /// Evaluate the best evaluation's agent (RUN/best/, `train.keep_best`) instead of
        /// the last checkpoint.
        #[arg(long)]
        best: bool,
        /// Draw every episode's path over the maze into this PNG (maze envs; one run, not a
        /// --seeds folder): reached episodes in green, the others in blue ending in a dot.
        #[arg(long)]
        paths: Option<PathBuf>,
        /// Film episodes side by side, rendered headless (EGL): OUT.gif, or OUT.mp4 through
        /// ffmpeg where it is installed. Mazes are seen from above, whole.
        #[arg(long)]
        video: Option<PathBuf>,
        /// Episodes in the video (side by side).
        #[arg(long, default_value_t = 3, value_parser = at_least_one)]
        video_episodes: usize,
    },
    /// Write a run's policy for use outside the framework: safetensors weights, a JSON
    /// description, reference actions and a NumPy (and PyTorch) module that rebuilds it.
    Export {
        /// Run folder written by `subgoal train` (a --seeds run: one member, RUN/seed-N).
        #[arg(long)]
        run: PathBuf,
        /// Folder for policy.safetensors, policy.json, reference.json, subgoal_policy.py.
        #[arg(long)]
        out: PathBuf,
    },
    /// Print a shell completion script: `subgoal completions bash > ~/.local/share/bash-completion/completions/subgoal`
    /// (zsh: into a folder on $fpath as `_subgoal`; fish: ~/.config/fish/completions/subgoal.fish).
    Completions {
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
    /// The goal-reaching ant's bars (a `configs/antmaze/ant_reacher.toml` run, or
    /// models/ant-reacher): fresh waypoints reached, and the umaze followed by BFS waypoints.
    Reacher {
        /// The controller's run folder.
        #[arg(long, default_value = "models/ant-reacher")]
        run: PathBuf,
        /// Fresh ant-reacher waypoints (episodes of 150 steps).
        #[arg(long, default_value_t = 200, value_parser = at_least_one)]
        waypoints: usize,
        /// antmaze-umaze episodes (700 steps) from the fixed start to the evaluation goal.
        #[arg(long, default_value_t = 50, value_parser = whole::<usize>)]
        maze_episodes: usize,
        /// Seeds the episodes' resets (the training evaluations use another stream).
        #[arg(long, default_value_t = 1_000_003, value_parser = whole::<u64>)]
        seed: u64,
    },
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Episodes, steps, per-episode return statistics (seed 003 Table 1) and flag counts.
    Info { file: PathBuf },
    /// A maze dataset's coverage: the xy of every row over the maze's walls (PNG).
    Coverage {
        file: PathBuf,
        /// The maze (antmaze-umaze / -medium / -large, maze2d-*; D4RL names accepted).
        #[arg(long)]
        env: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Keep the episodes whose return is at least the given quantile ("refined dataset").
    Filter {
        /// Between 0 (keep every episode) and 1 (keep only the best).
        #[arg(long, default_value_t = 0.5, allow_negative_numbers = true, value_parser = quantile_arg)]
        quantile: f64,
        input: PathBuf,
        output: PathBuf,
        /// Replace OUTPUT if it exists (otherwise an existing file is an error).
        #[arg(long)]
        force: bool,
    },
}

/// A whole number ≥ 0 (seeds, counts): a negative one is named as such rather than left to
/// clap's "invalid digit".
fn whole<T: std::str::FromStr>(text: &str) -> Result<T, String> {
    if text.trim_start().starts_with('-') {
        return Err("negative; expected a whole number ≥ 0".into());
    }
    text.parse()
        .map_err(|_| "expected a whole number ≥ 0".to_string())
}

/// A count that must be at least 1 (`collect --steps`, `tour --steps`).
fn at_least_one(text: &str) -> Result<usize, String> {
    match whole::<usize>(text) {
        Ok(0) | Err(_) => Err("expected a whole number ≥ 1".into()),
        Ok(n) => Ok(n),
    }
}

/// `collect --noise`: a Gaussian σ, finite and ≥ 0.
fn noise_sigma(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(x) if x.is_finite() && x >= 0.0 => Ok(x),
        _ => Err("expected a finite σ ≥ 0 (0: no noise; D4RL's noisy maze2d used 0.5)".into()),
    }
}

/// `dataset filter --quantile`: in [0, 1].
fn quantile_arg(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(q) if (0.0..=1.0).contains(&q) => Ok(q),
        _ => Err(
            "expected a quantile between 0 (keep every episode) and 1 (keep only the best)".into(),
        ),
    }
}

/// The error and its causes, each cause once: a crate error names its cause in its own
/// message, so anyhow's `{:#}` would print that cause twice.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !out.contains(&text) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&text);
        }
    }
    out
}

fn main() -> ExitCode {
    // With no Wayland session (neither variable set: a headless server, CI), Mesa's
    // device-select Vulkan layer still connects to the default Wayland socket while wgpu
    // enumerates adapters, and libwayland prints "error: XDG_RUNTIME_DIR is invalid or not set"
    // for each try. The layer only orders the adapters by the display's GPU, which a headless
    // run has none of (we pick the adapter ourselves), so it is switched off by its own
    // variable. Only our process and its children see it.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none()
        && std::env::var_os("WAYLAND_DISPLAY").is_none()
        && std::env::var_os("NODEVICE_SELECT").is_none()
    {
        // SAFETY: first thing in main, before any thread exists to read the environment.
        unsafe { std::env::set_var("NODEVICE_SELECT", "1") };
    }
    let cli = Cli::parse();
    // The documentation's commands are checked against this parser (tests/docs_commands.rs):
    // parsed, flags and values checked, nothing run.
    if std::env::var_os("SUBGOAL_PARSE_ONLY").is_some() {
        return ExitCode::SUCCESS;
    }
    // The commands that train stop cleanly on Ctrl-C / SIGTERM, with a checkpoint of the
    // step they were on (train::interrupt; sweeps install it where they train in this
    // process); the others keep the default action.
    use subgoal::interrupt::{install, install_with};
    match cli.command {
        Command::Train { .. } | Command::Demo { .. } => install(),
        Command::Collect { .. } => install_with(
            b"\n[subgoal] stopping: the collection writes nothing (again: quit at once)\n",
        ),
        Command::Plan { .. } => install_with(
            b"\n[subgoal] stopping after the episode in progress; no report is written (again: quit at once)\n",
        ),
        _ => {}
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            match e.downcast_ref::<subgoal::Error>() {
                // 128 + SIGINT, as a shell reports a job stopped by Ctrl-C.
                Some(subgoal::Error::Interrupted { .. }) => ExitCode::from(130),
                _ => ExitCode::FAILURE,
            }
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Export { run, out } => {
            subgoal::train::run_folder::check_run_folder(&run)?;
            let s = subgoal::train::export::export_run(&run, &out)?;
            println!(
                "exported the {} policy of {} (step {}, env {}) to {}; max |exported − agent| on the reference rows = {:.1e}",
                s.agent,
                run.display(),
                s.step,
                s.env,
                out.display(),
                s.max_diff
            );
            for f in &s.files {
                println!("  {}", f.display());
            }
            println!(
                "  in Python: import subgoal_policy; p = subgoal_policy.load({:?}); p.act(obs)",
                out.display().to_string()
            );
        }
        Command::Completions { shell } => {
            use clap::CommandFactory;
            clap_complete::generate(
                shell,
                &mut Cli::command(),
                "subgoal",
                &mut std::io::stdout(),
            );
        }
        Command::Envs => {
            let mut t = Table::new([
                "env",
                "obs",
                "act",
                "action range",
                "max steps",
                "dt",
                "goal",
                "reference",
            ]);
            for &name in ENV_NAMES {
                let env = make(name)?;
                let s = env.spec();
                let range = format!("[{}, {}]", s.action_low[0], s.action_high[0]);
                let goal = s
                    .goal
                    .as_ref()
                    .map_or("-".to_string(), |g| format!("xy, r={}", g.success_radius));
                t.row([
                    s.name.to_string(),
                    s.obs_dim.to_string(),
                    s.act_dim.to_string(),
                    range,
                    s.max_episode_steps.to_string(),
                    format!("{}", s.dt),
                    goal,
                    s.reference.to_string(),
                ]);
            }
            print!("{}", t.render());
        }
        Command::Demo {
            out,
            quick,
            seed,
            sets,
        } => {
            let _lock = subgoal::train::lock::lock_folder(&out, "demo")?;
            println!(
                "subgoal demo: HiGOC on maze2d-medium{} (seed {seed}) → {}",
                if quick { " (--quick)" } else { "" },
                out.display()
            );
            let start = std::time::Instant::now();
            let report = subgoal::higoc::demo::run(&subgoal::higoc::demo::DemoOptions {
                out: out.clone(),
                quick,
                seed,
                sets,
                quiet: false,
            })?;
            print!("{}", report.table().render());
            if let Some(m) = report.margins_text() {
                println!("{m}");
            }
            println!(
                "report: {} and {} ({:.0} s)",
                out.join("report.md").display(),
                out.join("report.json").display(),
                start.elapsed().as_secs_f64()
            );
        }
        Command::Plan {
            run,
            out,
            env,
            episodes,
            methods,
            device,
            planner_device,
            seed,
            plots,
            sets,
            baseline,
        } => {
            let opts = subgoal::higoc::PlanOptions {
                out: out.clone(),
                env,
                episodes,
                methods,
                device,
                planner_device,
                seed,
                plots,
                sets,
                baseline,
                quiet: false,
                run: run.clone(),
            };
            subgoal::train::run_folder::check_run_folder(&run)?;
            // A `--seeds` folder: every member, and the mean ± std over seeds.
            let seeds_run = subgoal::train::checkpoint::checkpoint_dir(&run).is_none()
                && !subgoal::train::runner::member_runs(&run).is_empty();
            let folder = if seeds_run {
                let report = subgoal::higoc::plan_seeds(&opts)?;
                print!("{}", report.table().render());
                if let Some(m) = report.margins_text() {
                    println!("{m}");
                }
                println!("{}", subgoal::higoc::report::FLAT_BASELINE_NOTE);
                println!("{}", serde_json::to_string(&report.over_seeds)?);
                report.folder
            } else {
                let report = subgoal::higoc::plan_run(&opts)?;
                print!("{}", report.table().render());
                if let Some(m) = report.margins_text() {
                    println!("{m}");
                }
                println!("{}", subgoal::higoc::report::FLAT_BASELINE_NOTE);
                println!("{}", serde_json::to_string(&report)?);
                report.folder
            };
            println!("report: {}", folder.join("report.md").display());
        }
        Command::Sweep { command } => sweep(command)?,
        Command::Tour { out, steps, seed } => {
            println!("subgoal tour: random rollouts ({steps} steps per env, seed {seed})");
            let report = subgoal::tour::run(&out, steps, seed)?;
            print!("{}", report.table());
            let summary = out.join("summary.txt");
            subgoal::files::write_atomic(&summary, report.table().as_bytes())?;
            for p in &report.pictures {
                println!("picture: {}", p.display());
            }
            println!("summary: {}", summary.display());
        }
        Command::Collect {
            env,
            steps,
            seed,
            out,
            policy,
            variant,
            noise,
            force,
        } => {
            subgoal::data::d4rl::check_output(&out, force)?;
            collect(&env, steps, seed, &out, &policy, variant, noise)?
        }
        Command::Dataset { command } => match command {
            DatasetCommand::Info { file } => {
                check_dataset_input(&file)?;
                print!("{}", subgoal::data::info_report(&file)?)
            }
            DatasetCommand::Coverage { file, env, out } => {
                let name = subgoal::env::canonical_name(&env).ok_or_else(|| {
                    subgoal::Error::UnknownEnv {
                        name: env.clone(),
                        known: ENV_NAMES.to_vec(),
                    }
                })?;
                let Some((grid, frame, goal)) = subgoal::tour::maze_picture(name) else {
                    anyhow::bail!(
                        "--env {env}: coverage pictures are of mazes; fix: pass antmaze-umaze/-medium/-large or maze2d-umaze/-medium/-large"
                    )
                };
                check_dataset_input(&file)?;
                let ds = subgoal::data::load_any(&file)?;
                let xy: Vec<[f64; 2]> = (0..ds.len())
                    .map(|i| [ds.obs(i)[0] as f64, ds.obs(i)[1] as f64])
                    .collect();
                subgoal::tour::draw_coverage(&grid, frame, &xy, goal).save_png(&out)?;
                println!("wrote {} ({} rows over {})", out.display(), ds.len(), name);
            }
            DatasetCommand::Filter {
                quantile,
                input,
                output,
                force,
            } => {
                check_dataset_input(&input)?;
                if same_file(&input, &output) {
                    anyhow::bail!(
                        "OUTPUT {} is the input file; fix: write the refined dataset to a new file (the input is never replaced)",
                        output.display()
                    );
                }
                subgoal::data::d4rl::check_output(&output, force)?;
                let summary = subgoal::data::filter_file(&input, &output, quantile)?;
                println!("{summary}");
                if summary.episodes_after == summary.episodes_before && quantile > 0.0 {
                    let ties = summary.at_threshold;
                    eprintln!(
                        "warning: the filter kept all {} episodes: the quantile-{quantile} threshold is {:.2} and {ties} {} return exactly that (ties at the threshold are kept), so OUTPUT is a copy of the input; fix: pass a higher --quantile, or filter a dataset whose returns differ",
                        summary.episodes_before,
                        summary.threshold,
                        if ties == 1 {
                            "episode has"
                        } else {
                            "episodes have"
                        },
                    );
                }
            }
        },
        Command::Train {
            config,
            out,
            device,
            steps,
            resume,
            seeds,
            jobs,
            sets,
        } => {
            if jobs == Some(0) {
                anyhow::bail!("--jobs 0: no member would train; fix: pass --jobs 1 or more");
            }
            if jobs.is_some() && seeds.is_none() {
                anyhow::bail!(
                    "--jobs trains the members of a --seeds run side by side; fix: add \
                     --seeds (e.g. --seeds 0..4), or drop --jobs"
                );
            }
            // `train` and `train_seeds` hold the folder's lock while they train.
            if resume {
                subgoal::train::run_folder::check_resume(&out, seeds.is_some())?;
            }
            if resume && config.is_some() {
                eprintln!(
                    "note: --resume continues with the run's own config.toml; --config is not read"
                );
            }
            let opts = subgoal::train::TrainOptions {
                config,
                out,
                device,
                steps,
                resume,
                sets,
                stop_after: None,
                quiet: false,
                online_members: subgoal::train::runner::OnlineMembers::from_jobs(jobs),
                progress: None,
                lockstep: None,
            };
            let seeds_run = seeds.is_some();
            let summaries = match seeds {
                Some(text) => {
                    let seeds = subgoal::train::members::parse_seeds(&text)
                        .map_err(|message| anyhow::anyhow!(message))?;
                    subgoal::train::members::train_seeds(&opts, &seeds)?
                }
                None => vec![subgoal::train::train(&opts)?],
            };
            for s in &summaries {
                println!(
                    "trained {} → step {} on {}",
                    s.run.display(),
                    s.step,
                    s.device
                );
                if let Some(r) = &s.last_eval {
                    print!("{}", r.table().render());
                }
                if let Some(c) = &s.checkpoint {
                    println!("checkpoint: {}", c.display());
                }
                println!("metrics: {}", s.run.join("metrics.jsonl").display());
                for p in &s.plots {
                    println!("plot: {}", p.display());
                }
            }
            if seeds_run {
                println!(
                    "plots over the seeds (mean ± std): {}",
                    opts.out.join("plots").display()
                );
            }
        }
        Command::Compare { runs, series, out } => {
            use subgoal::train::compare::{compare, parse_run};
            let runs: Vec<_> = runs.iter().map(|r| parse_run(r)).collect();
            let c = compare(&runs, &series, &out)?;
            print!("{}", c.table().render());
            println!("chart: {}", c.chart.display());
        }
        Command::Reacher {
            run,
            waypoints,
            maze_episodes,
            seed,
        } => {
            use subgoal::train::goal_reacher::{Reacher, reacher_report};
            let device =
                subgoal::nn::device::ChosenDevice::cpu("the controller acts on the CPU").device;
            let reacher = Reacher::load(&run, &device)?;
            let report = reacher_report(&reacher, waypoints, maze_episodes, seed)?;
            print!("{}", report.render());
            println!("{}", serde_json::to_string(&report)?);
        }
        Command::Eval {
            run,
            episodes,
            device,
            best,
            paths,
            video,
            video_episodes,
        } => {
            let saved = if best {
                subgoal::train::checkpoint::Saved::Best
            } else {
                subgoal::train::checkpoint::Saved::Last
            };
            subgoal::train::run_folder::check_run_folder(&run)?;
            // A `--seeds` run folder: every member, and the mean ± std over seeds.
            let seeds_run = subgoal::train::checkpoint::checkpoint_dir(&run).is_none()
                && !subgoal::train::runner::member_runs(&run).is_empty();
            if best {
                let members = if seeds_run {
                    subgoal::train::runner::member_runs(&run)
                        .into_iter()
                        .map(|(_, m)| m)
                        .collect()
                } else {
                    vec![run.clone()]
                };
                for m in members {
                    if let Some(dir) = subgoal::train::checkpoint::best_dir(&m) {
                        let b = subgoal::train::checkpoint::load_best(&dir)?;
                        println!(
                            "{}: best agent from step {} (score {:.3})",
                            m.display(),
                            b.step,
                            b.score
                        );
                    }
                }
            }
            if let Some(out) = &video {
                // A --seeds folder: its first member.
                let saved_run = match subgoal::train::runner::member_runs(&run).first() {
                    Some((_, first)) if seeds_run => first.clone(),
                    _ => run.clone(),
                };
                write_video(&saved_run, saved, video_episodes, out)?;
            }
            if seeds_run {
                if paths.is_some() {
                    anyhow::bail!(
                        "--paths draws one run's episodes and {} is a --seeds folder; fix: pass one member, e.g. --run {}",
                        run.display(),
                        run.join("seed-0").display()
                    );
                }
                let r = subgoal::train::runner::eval_seeds(&run, saved, episodes, device)?;
                print!("{}", r.table().render());
                println!("{}", serde_json::to_string(&r)?);
            } else {
                let (r, traces) =
                    subgoal::train::runner::eval_saved_traced(&run, saved, episodes, device)?;
                print!("{}", r.table().render());
                if let Some(png) = paths {
                    let Some((grid, frame, goal)) = subgoal::tour::maze_picture(&r.env) else {
                        anyhow::bail!(
                            "--paths draws maze envs and {} is {}; fix: drop --paths",
                            run.display(),
                            r.env
                        );
                    };
                    if traces.is_empty() {
                        anyhow::bail!(
                            "--paths: {} is an online run, whose evaluation records no paths; fix: drop --paths",
                            run.display()
                        );
                    }
                    let xy: Vec<_> = traces.iter().map(|t| t.xy.clone()).collect();
                    let reached: Vec<bool> = traces.iter().map(|t| t.success).collect();
                    subgoal::tour::draw_paths(&grid, frame, &xy, &reached, goal).save_png(&png)?;
                    eprintln!("wrote {} ({} episodes)", png.display(), traces.len());
                    // The ant's usual way to fail: on its back, where it stays.
                    if r.env.starts_with("antmaze") {
                        let flipped = traces
                            .iter()
                            .filter(|t| subgoal::env::ant_reacher::upside_down(&t.last_obs))
                            .count();
                        println!("{flipped} of {} episodes ended upside down", traces.len());
                    }
                }
                println!("{}", serde_json::to_string(&r)?);
            }
        }
    }
    Ok(())
}

/// `eval --video`: renders and writes `out` (.gif here, .mp4 through ffmpeg).
fn write_video(
    run: &std::path::Path,
    saved: subgoal::train::checkpoint::Saved,
    episodes: usize,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("");
    if ext != "gif" && ext != "mp4" {
        anyhow::bail!("--video {}: write .gif or .mp4", out.display());
    }
    // 10 frames per simulated second whatever the env's control period, at most ~300
    // frames an episode (a 1000-step episode at dt 0.1 plays in 30 s).
    let cfg = subgoal::train::ExperimentConfig::load(&run.join("config.toml"))?;
    let spec = make(&cfg.env.name)?.spec().clone();
    let every = ((0.1 / spec.dt).round() as usize)
        .max(spec.max_episode_steps.div_ceil(300))
        .max(1);
    let (frames, width, height) =
        subgoal::train::runner::record_saved(run, saved, episodes, (240, 240), every)?;
    match ext {
        "gif" => subgoal::env::render::write_gif(out, &frames, width, height, 10)?,
        _ => subgoal::env::render::write_mp4(out, &frames, width, height, 10)?,
    }
    println!(
        "wrote {} ({} frames of {episodes} episodes side by side, {width}×{height})",
        out.display(),
        frames.len()
    );
    Ok(())
}
