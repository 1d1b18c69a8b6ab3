//! Minari datasets (Minari 0.5 layout), flattened to the D4RL row layout.
//!
//! Folder: `<dataset>/data/metadata.json` + `<dataset>/data/main_data.hdf5` (the `data`
//! folder itself is accepted too). The HDF5 file holds one group `episode_{i}` per episode
//! with `observations` (T+1, ...), `actions` (T, ...), `rewards` (T,), `terminations` (T,),
//! `truncations` (T,) and optional `infos` (ignored). Episodes are read in numeric order of i.
//!
//! Flattening (episode of T steps → T rows): row t = (obs[t], actions[t], rewards[t],
//! terminations[t], truncations[t]); the final observation obs[T] has no row of its own (the
//! D4RL layout has none: the transition view takes obs[t+1] from the next row). It is not
//! lost: `next_observations` row t = obs[t+1], the true successor. The last row of each
//! episode carries the episode's end flag; when Minari recorded neither termination nor
//! truncation at the last step (collection stopped), the row is marked `timeouts` so the
//! episode boundary survives flattening. A flag set before the last step is an error: Minari
//! ends an episode at its first termination or truncation.
//!
//! Dict observation spaces (a subgroup per key): the keys `observation`, `achieved_goal`,
//! `desired_goal` are concatenated in that order, each optional (Gymnasium-Robotics goal
//! envs). `desired_goal` is also stored as `infos/goal`. Any other key is an error naming it,
//! because guessing an order would silently change the observation layout.
//!
//! metadata.json: `total_episodes` and `total_steps` are checked against the file when
//! present; `dataset_id` becomes the source.

use super::dataset::{Dataset, DatasetParts, Infos, Rows, check_finite, dataset_err};
use super::h5;
use crate::error::Result;
use std::path::{Path, PathBuf};

/// Dict-space keys that are concatenated into the observation, in this order.
pub const DICT_KEYS: [&str; 3] = ["observation", "achieved_goal", "desired_goal"];

/// The `data` folder of a Minari dataset: `dir/data` or `dir` itself.
pub fn data_dir(dir: &Path) -> Option<PathBuf> {
    [dir.join("data"), dir.to_path_buf()]
        .into_iter()
        .find(|d| d.join("metadata.json").is_file())
}

/// True when `path` looks like a Minari dataset folder.
pub fn is_minari(path: &Path) -> bool {
    path.is_dir() && data_dir(path).is_some()
}

/// Reads a Minari dataset folder into a validated [`Dataset`].
pub fn load(dir: &Path) -> Result<Dataset> {
    let data = data_dir(dir).ok_or_else(|| {
        dataset_err(
            &dir.join("data").join("metadata.json"),
            "metadata.json",
            None,
            "is missing",
            "pass the Minari dataset folder (the one holding data/metadata.json and data/main_data.hdf5)",
        )
    })?;
    let meta_path = data.join("metadata.json");
    let text = std::fs::read_to_string(&meta_path).map_err(|e| {
        dataset_err(
            &meta_path,
            "/",
            None,
            format!("cannot read: {e}"),
            "check the folder's permissions",
        )
    })?;
    let meta: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
        dataset_err(
            &meta_path,
            "/",
            Some(e.line()),
            format!("is not valid JSON: {e}"),
            "re-create the dataset's metadata.json",
        )
    })?;
    let meta_count = |key: &str| -> Result<Option<usize>> {
        match meta.get(key) {
            None | Some(serde_json::Value::Null) => Ok(None),
            Some(v) => v.as_u64().map(|n| Some(n as usize)).ok_or_else(|| {
                dataset_err(
                    &meta_path,
                    key,
                    None,
                    format!("is {v}, expected a non-negative integer"),
                    "fix metadata.json",
                )
            }),
        }
    };
    let total_episodes = meta_count("total_episodes")?;
    let total_steps = meta_count("total_steps")?;
    let dataset_id = meta
        .get("dataset_id")
        .and_then(|v| v.as_str())
        .map(str::to_string);

    let h5_path = data.join("main_data.hdf5");
    let file = h5::open(&h5_path)?;
    let names = file.member_names().map_err(|e| {
        dataset_err(
            &h5_path,
            "/",
            None,
            format!("cannot list episodes: {e}"),
            "re-create the dataset",
        )
    })?;
    let mut ids: Vec<(usize, String)> = names
        .into_iter()
        .filter_map(|n| {
            n.strip_prefix("episode_")
                .and_then(|i| i.parse().ok())
                .map(|i| (i, n))
        })
        .collect();
    ids.sort();
    if ids.is_empty() {
        return Err(dataset_err(
            &h5_path,
            "/",
            None,
            "holds no episode_{i} groups",
            "pass a Minari dataset with episodes",
        ));
    }
    if let Some(total) = total_episodes
        && total != ids.len()
    {
        return Err(dataset_err(
            &meta_path,
            "total_episodes",
            None,
            format!(
                "says {total} but main_data.hdf5 holds {} episode groups",
                ids.len()
            ),
            "re-create metadata.json or restore the missing episodes",
        ));
    }

    let mut acc = Accumulator::default();
    for (_, name) in &ids {
        let group = file.group(name).map_err(|e| {
            dataset_err(
                &h5_path,
                name,
                None,
                format!("is not a group ({e})"),
                "each episode_{i} must be a group",
            )
        })?;
        read_episode(&h5_path, name, &group, &mut acc)?;
    }
    if let Some(total) = total_steps
        && total != acc.rewards.len()
    {
        return Err(dataset_err(
            &meta_path,
            "total_steps",
            None,
            format!(
                "says {total} but the episodes hold {} steps",
                acc.rewards.len()
            ),
            "re-create metadata.json or restore the missing steps",
        ));
    }
    let obs_dim = acc.obs_dim.unwrap_or(0);
    let act_dim = acc.act_dim.unwrap_or(0);
    let goal_dim = acc.goal_dim;
    Dataset::new(DatasetParts {
        origin: h5_path,
        observations: Rows::new(acc.obs, obs_dim),
        actions: Rows::new(acc.actions, act_dim),
        rewards: acc.rewards,
        terminals: acc.terminals,
        timeouts: acc.timeouts,
        next_observations: Some(Rows::new(acc.next_obs, obs_dim)),
        infos: Infos {
            goal: goal_dim.map(|d| Rows::new(acc.goals, d)),
            qpos: None,
            qvel: None,
        },
        source: Some(match dataset_id {
            Some(id) => format!("minari:{id}"),
            None => format!("minari:{}", dir.display()),
        }),
    })
}

#[derive(Default)]
struct Accumulator {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminals: Vec<bool>,
    timeouts: Vec<bool>,
    goals: Vec<f32>,
    obs_dim: Option<usize>,
    act_dim: Option<usize>,
    goal_dim: Option<usize>,
    /// Which dict keys the first episode had, so later episodes must match.
    dict_keys: Option<Vec<String>>,
}

/// The observation of one episode, as (T+1) rows of `dim`, plus `desired_goal` if any.
struct EpisodeObs {
    data: Vec<f32>,
    dim: usize,
    rows: usize,
    keys: Vec<String>,
    desired_goal: Option<(Vec<f32>, usize)>,
}

fn read_obs(path: &Path, episode: &str, group: &hdf5::Group) -> Result<EpisodeObs> {
    let key = format!("{episode}/observations");
    if let Ok(ds) = group.dataset("observations") {
        let col = h5::read_floats(&ds, path, &key)?;
        check_finite(path, &key, &col.data, col.dim().max(1), 0)?;
        let (rows, dim) = (col.rows(), col.dim());
        return Ok(EpisodeObs {
            data: col.data,
            dim,
            rows,
            keys: Vec::new(),
            desired_goal: None,
        });
    }
    let sub = group.group("observations").map_err(|_| {
        dataset_err(
            path,
            &key,
            None,
            "is missing",
            "each episode needs observations (a dataset, or a group for dict spaces)",
        )
    })?;
    let names = sub.member_names().map_err(|e| {
        dataset_err(
            path,
            &key,
            None,
            format!("cannot list: {e}"),
            "re-create the dataset",
        )
    })?;
    if let Some(other) = names.iter().find(|n| !DICT_KEYS.contains(&n.as_str())) {
        return Err(dataset_err(
            path,
            &format!("{key}/{other}"),
            None,
            format!(
                "dict observation key `{other}` is not supported (only {})",
                DICT_KEYS.join(", ")
            ),
            "convert the dataset so its observation dict holds only observation/achieved_goal/desired_goal",
        ));
    }
    let mut parts = Vec::new();
    for k in DICT_KEYS.iter().filter(|k| names.iter().any(|n| n == *k)) {
        let sub_key = format!("{key}/{k}");
        let ds = sub.dataset(k).map_err(|e| {
            dataset_err(
                path,
                &sub_key,
                None,
                format!("is not a dataset ({e})"),
                "nested dict spaces are not supported",
            )
        })?;
        let col = h5::read_floats(&ds, path, &sub_key)?;
        check_finite(path, &sub_key, &col.data, col.dim().max(1), 0)?;
        parts.push((k.to_string(), col));
    }
    if parts.is_empty() {
        return Err(dataset_err(
            path,
            &key,
            None,
            "is an empty dict",
            "store at least the `observation` key",
        ));
    }
    let rows = parts[0].1.rows();
    if let Some((k, col)) = parts.iter().find(|(_, c)| c.rows() != rows) {
        return Err(dataset_err(
            path,
            &format!("{key}/{k}"),
            None,
            format!(
                "has {} rows but {}/{} has {rows}",
                col.rows(),
                key,
                parts[0].0
            ),
            "every dict key needs one row per observation (T+1)",
        ));
    }
    let dim: usize = parts.iter().map(|(_, c)| c.dim()).sum();
    let mut data = Vec::with_capacity(rows * dim);
    for r in 0..rows {
        for (_, c) in &parts {
            let d = c.dim();
            data.extend_from_slice(&c.data[r * d..(r + 1) * d]);
        }
    }
    let keys: Vec<String> = parts.iter().map(|(k, _)| k.clone()).collect();
    let desired_goal = parts
        .into_iter()
        .find(|(k, _)| k == "desired_goal")
        .map(|(_, c)| {
            let d = c.dim();
            (c.data, d)
        });
    Ok(EpisodeObs {
        data,
        dim,
        rows,
        keys,
        desired_goal,
    })
}

fn read_episode(path: &Path, name: &str, group: &hdf5::Group, acc: &mut Accumulator) -> Result<()> {
    let fix_missing =
        "each Minari episode needs observations, actions, rewards, terminations and truncations";
    let actions_key = format!("{name}/actions");
    let actions = h5::read_floats(
        &h5::required_dataset(group, path, "actions", fix_missing)
            .map_err(|e| rename_key(e, name))?,
        path,
        &actions_key,
    )?;
    let t = actions.rows();
    if t == 0 {
        return Err(dataset_err(
            path,
            &actions_key,
            None,
            "the episode has 0 steps (an empty episode)",
            "drop empty episodes from the dataset",
        ));
    }
    check_finite(path, &actions_key, &actions.data, actions.dim().max(1), 0)?;
    let obs = read_obs(path, name, group)?;
    if obs.rows != t + 1 {
        return Err(dataset_err(
            path,
            &format!("{name}/observations"),
            None,
            format!(
                "has {} rows, expected T + 1 = {} (T = {t} actions)",
                obs.rows,
                t + 1
            ),
            "Minari stores the final observation too: observations must have one row more than actions",
        ));
    }
    let rewards_key = format!("{name}/rewards");
    let rewards = h5::read_floats(
        &h5::required_dataset(group, path, "rewards", fix_missing)
            .map_err(|e| rename_key(e, name))?,
        path,
        &rewards_key,
    )?;
    if rewards.rows() != t || rewards.dim() != 1 {
        return Err(dataset_err(
            path,
            &rewards_key,
            None,
            format!("has shape {:?}, expected [{t}]", rewards.shape),
            "one reward per step",
        ));
    }
    check_finite(path, &rewards_key, &rewards.data, 1, 0)?;
    let flags = |key: &str| -> Result<Vec<bool>> {
        let full = format!("{name}/{key}");
        let ds =
            h5::required_dataset(group, path, key, fix_missing).map_err(|e| rename_key(e, name))?;
        let (v, shape) = h5::read_flags(&ds, path, &full)?;
        if v.len() != t || shape.len() != 1 {
            return Err(dataset_err(
                path,
                &full,
                None,
                format!("has shape {shape:?}, expected [{t}]"),
                "one flag per step",
            ));
        }
        if let Some(row) = v[..t - 1].iter().position(|&f| f) {
            return Err(dataset_err(
                path,
                &full,
                Some(row),
                format!("is set before the episode's last step ({})", t - 1),
                "split the episode at its first termination/truncation",
            ));
        }
        Ok(v)
    };
    let mut terminations = flags("terminations")?;
    let mut truncations = flags("truncations")?;

    let check_dim = |slot: &mut Option<usize>, dim: usize, key: &str| -> Result<()> {
        match *slot {
            Some(d) if d != dim => Err(dataset_err(
                path,
                &format!("{name}/{key}"),
                None,
                format!("has {dim} values per row but earlier episodes have {d}"),
                "all episodes must share one observation and action space",
            )),
            _ => {
                *slot = Some(dim);
                Ok(())
            }
        }
    };
    check_dim(&mut acc.obs_dim, obs.dim, "observations")?;
    check_dim(&mut acc.act_dim, actions.dim(), "actions")?;
    match &acc.dict_keys {
        Some(keys) if *keys != obs.keys => {
            return Err(dataset_err(
                path,
                &format!("{name}/observations"),
                None,
                format!(
                    "has dict keys {:?} but earlier episodes have {keys:?}",
                    obs.keys
                ),
                "all episodes must share one observation space",
            ));
        }
        _ => acc.dict_keys = Some(obs.keys.clone()),
    }
    if let Some((goal, d)) = &obs.desired_goal {
        check_dim(&mut acc.goal_dim, *d, "observations/desired_goal")?;
        acc.goals.extend_from_slice(&goal[..t * d]);
    }

    let d = obs.dim;
    acc.obs.extend_from_slice(&obs.data[..t * d]);
    acc.next_obs.extend_from_slice(&obs.data[d..(t + 1) * d]);
    acc.actions.extend_from_slice(&actions.data);
    acc.rewards.extend_from_slice(&rewards.data);
    // Keep the episode boundary even when Minari recorded no end flag at the last step.
    if !terminations[t - 1] && !truncations[t - 1] {
        truncations[t - 1] = true;
    }
    acc.terminals.append(&mut terminations);
    acc.timeouts.append(&mut truncations);
    Ok(())
}

/// Prefixes the episode group to the key of a missing-key error.
fn rename_key(e: crate::error::Error, episode: &str) -> crate::error::Error {
    match e {
        crate::error::Error::Dataset {
            path,
            key,
            row,
            message,
            fix,
        } => crate::error::Error::Dataset {
            path,
            key: format!("{episode}/{key}"),
            row,
            message,
            fix,
        },
        other => other,
    }
}
