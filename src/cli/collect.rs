//! `subgoal collect`: datasets from random or trained-policy rollouts, and the antmaze
//! collection with the goal-reaching ant.

use subgoal::env::ENV_NAMES;

/// `collect --variant`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum AntmazeVariantArg {
    Fixed,
    Diverse,
    Play,
}

pub fn collect(
    env: &str,
    steps: usize,
    seed: u64,
    out: &std::path::Path,
    policy: &str,
    variant: Option<AntmazeVariantArg>,
    noise: Option<f64>,
) -> anyhow::Result<()> {
    use subgoal::data::collect;
    use subgoal::env::maze::MazeLayout;
    let name = subgoal::env::canonical_name(env).ok_or_else(|| subgoal::Error::UnknownEnv {
        name: env.to_string(),
        known: ENV_NAMES.to_vec(),
    })?;
    if steps == 0 {
        anyhow::bail!("--steps must be at least 1");
    }
    if let Some(layout) = name.strip_prefix("antmaze-") {
        return collect_antmaze(
            env,
            MazeLayout::from_name(layout).expect("antmaze layout"),
            steps,
            seed,
            out,
            policy,
            variant,
        );
    }
    if variant.is_some() {
        anyhow::bail!("--variant applies to antmaze envs, not {name}; fix: leave it out");
    }
    // A saved policy: the checkpoint of a `subgoal train` run, acting deterministically.
    let agent = if policy == "random" {
        None
    } else {
        let run = std::path::Path::new(policy);
        let dir = subgoal::train::checkpoint::checkpoint_dir(run).ok_or_else(|| {
            anyhow::anyhow!("--policy {policy}: no checkpoint there; pass `random` or a `subgoal train --out` folder")
        })?;
        let device =
            subgoal::nn::device::ChosenDevice::cpu("collect runs the policy on the CPU").device;
        Some(subgoal::agents::registry::load_checkpoint(&dir, &device)?)
    };
    // The collectors label and style the bar themselves (`report::progress::bar_style`).
    let bar = subgoal::progress::new_bar(steps as u64);
    let ds = if let Some(agent) = agent {
        if agent.dims().goal_dim != 0 {
            anyhow::bail!(
                "--policy {policy}: a goal-conditioned agent needs a goal; collect rolls out goal-free policies"
            );
        }
        if agent.dims().obs_dim != subgoal::env::make(name)?.spec().obs_dim {
            anyhow::bail!(
                "--policy {policy}: the agent takes {}-dim observations, {name}'s are {}; fix: pass a run trained on {name}, or the env it was trained on",
                agent.dims().obs_dim,
                subgoal::env::make(name)?.spec().obs_dim
            );
        }
        let mut act = |obs: &[f32]| agent.act(obs, None, true).expect("dims checked above");
        collect::collect_rollouts(name, steps, seed, Some(&mut act), noise, &bar)?
    } else if let Some(layout) = name.strip_prefix("maze2d-") {
        collect::collect_maze2d(
            MazeLayout::from_name(layout).expect("maze2d layout"),
            steps,
            seed,
            noise,
            &bar,
        )?
    } else {
        collect::collect_rollouts(name, steps, seed, None, noise, &bar)?
    };
    bar.finish();
    let source = ds.source().unwrap_or("subgoal collect").to_string();
    subgoal::data::d4rl::save(out, &ds, &source)?;
    println!(
        "wrote {} ({} rows, {} episodes)",
        out.display(),
        ds.len(),
        ds.episodes().len()
    );
    Ok(())
}

/// `collect --env antmaze-*`: the goal-reaching ant of `policy` through the maze
/// (`data::collect::collect_antmaze`).
pub fn collect_antmaze(
    env: &str,
    layout: subgoal::env::maze::MazeLayout,
    steps: usize,
    seed: u64,
    out: &std::path::Path,
    policy: &str,
    variant: Option<AntmazeVariantArg>,
) -> anyhow::Result<()> {
    use subgoal::data::collect::AntmazeVariant;
    if policy == "random" {
        anyhow::bail!(
            "--env {env}: antmaze data is collected by a goal-reaching ant driven through the maze, not random actions; fix: pass --policy models/ant-reacher (the released controller) or a run trained with `subgoal train --config configs/antmaze/ant_reacher.toml`"
        );
    }
    let lower = env.to_ascii_lowercase();
    let variant = match variant {
        Some(AntmazeVariantArg::Fixed) => AntmazeVariant::FixedGoal,
        Some(AntmazeVariantArg::Diverse) => AntmazeVariant::Diverse,
        Some(AntmazeVariantArg::Play) => AntmazeVariant::Play,
        None if lower.contains("-diverse") => AntmazeVariant::Diverse,
        None if lower.contains("-play") => AntmazeVariant::Play,
        None => AntmazeVariant::FixedGoal,
    };
    let device =
        subgoal::nn::device::ChosenDevice::cpu("collect runs the policy on the CPU").device;
    let reacher =
        subgoal::train::goal_reacher::Reacher::load(std::path::Path::new(policy), &device)
            .map_err(|e| anyhow::anyhow!("--policy {policy}: {e}"))?;
    let mut act = |obs: &[f32], waypoint: [f64; 2]| {
        reacher.act(&obs[..29], &[waypoint[0] as f32, waypoint[1] as f32])
    };
    let bar = subgoal::progress::new_bar(steps as u64);
    let ds = subgoal::data::collect::collect_antmaze(layout, variant, steps, seed, &mut act, &bar)?;
    bar.finish();
    let source = ds.source().unwrap_or("subgoal collect").to_string();
    subgoal::data::d4rl::save(out, &ds, &source)?;
    println!(
        "wrote {} ({} rows, {} episodes, {} rows rewarded)",
        out.display(),
        ds.len(),
        ds.episodes().len(),
        ds.rewards().iter().filter(|&&r| r > 0.0).count()
    );
    Ok(())
}

/// The same file under two spellings (`./a.hdf5`, an absolute path, a link).
pub fn same_file(a: &std::path::Path, b: &std::path::Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// A dataset argument (`dataset info FILE`, `dataset filter INPUT`) that is missing, or a
/// folder that is not a Minari dataset, said plainly before any HDF5 reading.
pub fn check_dataset_input(path: &std::path::Path) -> anyhow::Result<()> {
    if !path.exists() {
        anyhow::bail!(
            "{} does not exist; fix: check the path (relative paths start at the current folder)",
            path.display()
        );
    }
    if path.is_dir() && !subgoal::data::minari::is_minari(path) {
        let files: Vec<String> = std::fs::read_dir(path)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".hdf5") || n.ends_with(".h5"))
            .take(5)
            .collect();
        let holds = if files.is_empty() {
            String::new()
        } else {
            format!(" (it holds {})", files.join(", "))
        };
        anyhow::bail!(
            "{} is a folder but not a Minari dataset folder: one holds data/metadata.json and data/main_data.hdf5 (or is that data/ folder itself){holds}; fix: pass a D4RL .hdf5 file or a Minari dataset folder",
            path.display()
        );
    }
    Ok(())
}
