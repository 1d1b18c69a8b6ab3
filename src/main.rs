//! The `subgoal` command line.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use subgoal::env::{make, ENV_NAMES};
use subgoal::report::table::Table;

#[derive(Parser)]
#[command(name = "subgoal", version, about = "Hierarchical, goal-conditioned offline RL")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List every environment with its dimensions and reference semantics.
    Envs,
    /// Run the main demo (for now: the environment tour).
    Demo {
        /// Folder for the pictures and the summary.
        #[arg(long, default_value = "runs/demo")]
        out: PathBuf,
        /// Env steps per environment.
        #[arg(long, default_value_t = 400)]
        steps: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Envs => {
            let mut t = Table::new(["env", "obs", "act", "action range", "max steps", "dt", "goal", "reference"]);
            for &name in ENV_NAMES {
                let env = make(name)?;
                let s = env.spec();
                let range = format!("[{}, {}]", s.action_low[0], s.action_high[0]);
                let goal = s.goal.as_ref().map_or("-".to_string(), |g| format!("xy, r={}", g.success_radius));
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
        Command::Demo { out, steps, seed } => {
            println!("subgoal demo: environment tour ({steps} steps per env, seed {seed})");
            let report = subgoal::tour::run(&out, steps, seed)?;
            print!("{}", report.table());
            let summary = out.join("summary.txt");
            subgoal::report::write_atomic(&summary, report.table().as_bytes())?;
            for p in &report.pictures {
                println!("picture: {}", p.display());
            }
            println!("summary: {}", summary.display());
        }
    }
    Ok(())
}
